"""`dexmpc adapt`: Evolutionary Adaptation of a task's cost weights by a VLM watching the hand.

    dexmpc adapt TASK --describe TEXT --provider openai|anthropic|offline [--model M] [--base-url URL]
                 [--iterations 4] [--run-seconds 30] [--video-seconds 10] [--frames 10] [--out DIR] [--resume]
                 [--planner ps|mppi|cem] [planner settings; MPPI's lambda: --planner-temperature]

API keys come only from the environment (OPENAI_API_KEY, ANTHROPIC_API_KEY, or --api-key-env).

Exit codes: 0 the session ran (a rejected reply is repaired once, else the previous weights are
kept); 1 the provider gave no usable answer (connection, 5xx or 429 after the SDK's retries, or two
unreadable HTTP bodies in a row) -- the finished iterations are kept and --resume continues them;
2 bad input or a fatal provider error (bad key, 4xx); 130 interrupted.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from dexmpc.cli import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_USAGE, PROG
from dexmpc.cli.argtypes import integer, number, seed
from dexmpc.cli.planner_args import add_planner_arguments, planner_overrides
from dexmpc.cost.weights import ConfigError
from dexmpc.runtime.episode import EpisodeInterrupted
from dexmpc.runtime.spec import SEED_LIMIT
from dexmpc.tasks.registry import get_task_class, task_names
from dexmpc.vlm.adapt import Adaptation, AdaptSettings, resume_settings
from dexmpc.vlm.providers import ProviderError, make_provider

EXIT_CODES_HELP = (
    "exit codes: 0 done (a bad reply is repaired once, else the previous weights are kept); "
    "1 the provider gave no usable answer after retries, or two unreadable HTTP bodies in a row "
    "(finished iterations are kept: continue with --resume); 2 bad input or a fatal provider error "
    "(bad key, 4xx); 130 interrupted"
)

# (dest, AdaptSettings field) of options that default from the session on --resume
_SESSION_OPTIONS = {
    "describe": "description",
    "iterations": "iterations",
    "run_seconds": "run_seconds",
    "video_seconds": "video_seconds",
    "frames": "frames",
    "frame_size": "frame_size",
    "image_format": "image_format",
    "video_size": "video_size",
    "video_fps": "video_fps",
    "axis": "axis",
    "seed": "seed",
    "pause_seconds": "pause_seconds",
    "max_total_tokens": "max_total_tokens",
    "max_total_frames": "max_total_frames",
    "max_reply_tokens": "max_reply_tokens",
    "nthread": "nthread",
}


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 320x240 (got {text!r})") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"width and height must be between 16 and 4096 (got {text!r})")
    return w, h


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "adapt",
        help="tune a task's cost weights with a VLM watching videos of the hand (Evolutionary Adaptation)",
        description=(
            "Evolutionary Adaptation (Hess et al., Sec. III-C): a proposer (a vision-language model, or the "
            "offline rule) proposes cost weights, the MPC runs with them, the proposer watches frames of the "
            "run with its metrics and proposes again. Every iteration is checkpointed in --out; --resume "
            "continues after the last finished one. API keys are read from the environment only."
        ),
        epilog=EXIT_CODES_HELP,
        allow_abbrev=False,
    )
    p.add_argument("task", metavar="TASK", help=f"task name: {', '.join(task_names())}")
    p.add_argument("--describe", metavar="TEXT", help="the task in words (default for rolling/flipping: the paper's)")
    p.add_argument(
        "--provider",
        choices=("openai", "anthropic", "offline"),
        help="openai: any OpenAI-compatible server; anthropic; offline: a metrics rule, not a VLM",
    )
    p.add_argument("--model", help="model name (openai/anthropic), e.g. gpt-4o, claude-sonnet-4-5, llava")
    p.add_argument("--base-url", metavar="URL", help="API base URL, e.g. http://localhost:11434/v1 (Ollama)")
    p.add_argument("--api-key-env", metavar="NAME", help="environment variable holding the API key")
    p.add_argument(
        "--schema-mode",
        choices=("json_schema", "json_object", "tool", "output_format", "none"),
        help="how the reply schema is requested (openai: json_schema|json_object|none, default json_schema; "
        "anthropic: tool|output_format|none, default tool); replies are always validated locally",
    )
    p.add_argument("--iterations", type=integer(1), help="at most this many iterations (default: 4)")
    p.add_argument("--run-seconds", type=number(), help="simulated seconds per run (default: 30)")
    p.add_argument("--video-seconds", type=number(), help="seconds filmed at the end of each run (default: 10)")
    p.add_argument("--frames", type=integer(0), help="frames sent to the proposer per run (default: 10)")
    p.add_argument("--frame-size", type=_size, metavar="WxH", help="size of the frames sent (default: 320x240)")
    p.add_argument("--image-format", choices=("jpeg", "png"), help="encoding of the frames sent (default: jpeg)")
    p.add_argument("--video-size", type=_size, metavar="WxH", help="size of the MP4 kept per run (default: 320x240)")
    p.add_argument("--video-fps", type=int, choices=(1, 2, 3, 5, 6, 10, 15, 30), help="MP4 frame rate (default: 10)")
    p.add_argument("--axis", help="rolling axis: +x -x +y -y +z -z (default: the task's)")
    p.add_argument("--seed", type=seed, help=f"random seed of every run, 0 to {SEED_LIMIT - 1} (default: 0)")
    p.add_argument("--out", metavar="DIR", help="session folder (default: runs/adapt/TASK-TIMESTAMP)")
    p.add_argument(
        "--resume", action="store_true", help="continue the session in --out after its last finished iteration"
    )
    p.add_argument(
        "--pause-seconds", type=number(allow_zero=True), help="sleep between iterations (paper: 60; default: 0)"
    )
    p.add_argument("--max-total-tokens", type=integer(1), help="stop before a call once this many tokens were used")
    p.add_argument("--max-total-frames", type=integer(0), help="frames sent over the whole session, at most")
    p.add_argument("--max-reply-tokens", type=integer(64), help="max tokens of one reply (default: 2000)")
    p.add_argument("--max-retries", type=integer(0), default=4, help="SDK retries on 429/5xx/timeouts (default: 4)")
    p.add_argument("--timeout", type=number(), default=120.0, help="seconds per request (default: 120)")
    p.add_argument("--temperature", type=number(allow_zero=True), help="sampling temperature (default: the server's)")
    p.add_argument("--keep-going", action="store_true", help="do not stop when the proposer judges a run a success")
    p.add_argument("--nthread", type=integer(1), help="rollout threads (default: CPU count)")
    add_planner_arguments(
        p,
        title="planner of every run (default: the task's; see docs/planners.md); MPPI's temperature is "
        "--planner-temperature here (--temperature is the proposer's)",
        renamed={"temperature": "planner_temperature"},
    )
    p.set_defaults(func=run)
    return p


def _say(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def _settings(args: argparse.Namespace, out_dir: Path):
    given = {field: getattr(args, dest) for dest, field in _SESSION_OPTIONS.items()}
    given["stop_on_success"] = False if args.keep_going else None
    given["planner"] = planner_overrides(args) or None  # none given: the saved session's on --resume
    if args.resume and (out_dir / "session.json").is_file():
        settings = resume_settings(out_dir, given)
        if settings.task != args.task:
            raise ConfigError(f"cannot resume: {out_dir} holds a {settings.task!r} session, not {args.task!r}")
        return settings
    if given["description"] is None:
        given["description"] = get_task_class(args.task).description  # the paper's words (Sec. III-C)
        if given["description"] is None:
            raise ConfigError(f"--describe is required for task {args.task!r} (say what the task is)")
    return AdaptSettings(task=args.task, **{k: v for k, v in given.items() if v is not None})


def _provider(args: argparse.Namespace, out_dir: Path, seed: int):
    name, model, base_url = args.provider, args.model, args.base_url
    session = out_dir / "session.json"
    if args.resume and session.is_file():
        saved = json.loads(session.read_text()).get("proposer", {})
        name = name or saved.get("provider")
        model = model or (saved.get("model") if name == saved.get("provider") else None)
        if base_url is None and name == saved.get("provider") and name != "offline" and not args.base_url:
            base_url = saved.get("base_url")
    if not name:
        raise ConfigError("--provider is required: openai, anthropic or offline")
    if args.schema_mode:
        allowed = {"openai": ("json_schema", "json_object", "none"), "anthropic": ("tool", "output_format", "none")}
        if name in allowed and args.schema_mode not in allowed[name]:
            raise ConfigError(f"--schema-mode {args.schema_mode} is not one of {name}'s: {', '.join(allowed[name])}")
    return make_provider(
        name,
        model,
        base_url=base_url,
        api_key_env=args.api_key_env,
        max_retries=args.max_retries,
        timeout_s=args.timeout,
        schema_mode=args.schema_mode if name != "offline" else None,
        temperature=args.temperature,
        seed=seed,
    )


def _print_summary(summary: dict, out_dir: Path) -> None:
    console = Console()
    label = summary["proposer"]["label"]
    console.print(f"[bold]{summary['task']}[/bold]  proposer: {label}", highlight=False)
    table = Table(header_style="bold")
    for name in ("iteration", "score", "accepted", "weights", "propose s", "run s", "render s", "encode s", "ours s"):
        table.add_column(name, justify="right")
    for rec in summary["iterations"]:
        t = rec["timing"]
        table.add_row(
            str(rec["iteration"]),
            f"{rec['score']:.4f}",
            "yes" if rec["accepted"] else "no",
            rec["weights_source"],
            f"{t['propose_s']:.2f}",
            f"{t['run_s']:.1f}",
            f"{t['render_s']:.1f}",
            f"{t['encode_s']:.2f}",
            f"{t['ours_s']:.1f}",
        )
    console.print(table)
    best = summary.get("best")
    if best:
        console.print(f"best: iteration {best['iteration']}, score {best['score']:.4f}", highlight=False)
    console.print(f"stopped: {summary['stop_reason']}", highlight=False)
    console.print(f"report: {out_dir / 'report.html'} (and report.md, summary.json)", highlight=False)


def run(args: argparse.Namespace) -> int:
    if args.resume and not args.out:
        raise ConfigError("--resume needs --out DIR (the session folder to continue)")
    if args.out:
        out_dir = Path(args.out).expanduser()
    else:
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out_dir = Path("runs") / "adapt" / f"{args.task}-{stamp}"
    if args.resume and not (out_dir / "session.json").is_file():
        raise ConfigError(f"nothing to resume: {out_dir / 'session.json'} does not exist")
    settings = _settings(args, out_dir)
    provider = _provider(args, out_dir, settings.seed)
    loop = Adaptation(settings, provider, out_dir, resume=args.resume, progress=_say)
    if loop.history:
        _say(f"resuming {out_dir} after iteration {len(loop.history)}")

    def how_to_continue() -> str:
        if loop.started:
            return f"the finished iterations are kept; continue with: dexmpc adapt {args.task} --out {out_dir} --resume"
        return "no iteration finished, so there is nothing to resume; run the same command again"

    try:
        summary = loop.run()
    except ProviderError as exc:
        _say(f"error: {exc}")
        if not exc.fatal:
            _say(how_to_continue())
        return EXIT_USAGE if exc.fatal else EXIT_FAILED
    except (EpisodeInterrupted, KeyboardInterrupt):
        _say(f"interrupted; {how_to_continue()}")
        return EXIT_INTERRUPTED
    _print_summary(summary, out_dir)
    return 0
