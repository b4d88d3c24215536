"""Evolutionary Adaptation of the cost weights with video feedback (Hess et al., Sec. III-C).

The loop, per iteration i:

1. Ask the proposer for weights. Iteration 1: context (role, weights template with meanings,
   units and ranges), the task in words, "propose weights and your success criteria". Later:
   the same context plus a reflection prompt with the frames of run i-1, its measured metrics and
   task score, the proposer's own success criteria for it, and a table of all earlier iterations
   with the best so far.
2. Validate the reply strictly (`schema.parse_reply`); a bad reply is sent back once for repair;
   if the repair is bad too, the iteration reuses the previous iteration's weights.
3. Run the MPC for ``run_seconds`` with the weights, rendering the last ``video_seconds`` from the
   fixed side camera (MP4 kept for people), sample ``frames`` frames for the proposer, score.
4. Checkpoint: everything of the iteration is written to ``iter_NNN.partial/`` and renamed to
   ``iter_NNN/`` in one step; then summary.json, best_weights.toml and the report are rewritten.
   The session marker (session.json) is written with iteration 1's checkpoint, so a session whose
   first iteration never finished leaves nothing that blocks a new one in the same folder.

A reply that cannot be used -- invalid JSON or weights, or an HTTP 200 whose body is no API reply
at all (empty, not JSON, a web page) -- gets one repair turn; if that fails too, the previous
weights are kept. Two unreadable bodies in a row stop the loop with a `ProviderError` (the server
does not speak the protocol). Replies are stored cut to `MAX_STORED_REPLY` characters and echoed
in the repair turn cut to `MAX_ECHOED_REPLY`.

Stops after ``iterations`` iterations, when the proposer judges the last run a success (unless
``stop_on_success`` is off), or when the token budget is spent. ``resume`` continues after the last
finished iteration: a partial one (killed mid-way) is discarded and redone, a finished one is never
repeated. Proposers only see the history that is on disk, so a resumed loop asks what an
uninterrupted one would have asked.
"""

from __future__ import annotations

import datetime as dt
import inspect
import json
import math
import os
import shutil
import string
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from dexmpc.cost.weights import ConfigError, CostConfig
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.planners.sampling import SamplingConfig
from dexmpc.runtime.episode import planner_settings, run_task, to_jsonable
from dexmpc.runtime.outputs import toml_value
from dexmpc.runtime.spec import SEED_LIMIT, RunSpec
from dexmpc.tasks.registry import get_task_class
from dexmpc.tuning.score import score_formula, task_score
from dexmpc.vlm.providers import Completion, ImagePart, Provider, ProviderError, Request, redact
from dexmpc.vlm.report import write_report
from dexmpc.vlm.schema import (
    ParsedReply,
    baseline_weights,
    format_weights,
    merged_cost,
    parse_reply,
    task_terms,
    term_ranges,
    weights_template,
)

FORMAT_VERSION = 1
SESSION_FILE = "session.json"
SUMMARY_FILE = "summary.json"
STOP_FILE = "stop.json"
RECORD_FILE = "record.json"
PARTIAL_SUFFIX = ".partial"
# what a session that never started may leave behind (killed in iteration 1, or failed in its run)
UNSTARTED_LEFTOVERS = ("iter_001" + PARTIAL_SUFFIX, SESSION_FILE + ".tmp")
MAX_STORED_REPLY = 64 * 1024  # characters of one reply kept in the session folder
MAX_ECHOED_REPLY = 4 * 1024  # characters of a rejected reply sent back in the repair turn

PROMPTS = resources.files("dexmpc.vlm") / "prompts"


def prompt_text(name: str) -> str:
    """An editable prompt template shipped in dexmpc/vlm/prompts/."""
    return (PROMPTS / name).read_text(encoding="utf-8")


def render_prompt(name: str, **values: object) -> str:
    """Fill a template's ``$name`` placeholders; KeyError names a missing one."""
    return string.Template(prompt_text(name)).substitute({k: str(v) for k, v in values.items()}).strip()


def metric_help() -> dict[str, str]:
    out = {}
    for line in prompt_text("metrics.txt").splitlines():
        if line.strip() and not line.startswith("#") and "|" in line:
            key, text = (part.strip() for part in line.split("|", 1))
            out[key] = text
    return out


def cut_reply(text: str, limit: int) -> str:
    """`text` cut to `limit` characters, with a marker saying so (a reply may be megabytes)."""
    if len(text) <= limit:
        return text
    return text[:limit] + f"\n[... cut: the reply had {len(text)} characters; only the first {limit} are kept]"


# --- settings ------------------------------------------------------------------------------------


@dataclass
class AdaptSettings:
    """What defines an adaptation session (saved in session.json) and its runtime knobs."""

    task: str
    description: str
    iterations: int = 4
    run_seconds: float = 30.0
    video_seconds: float = 10.0
    frames: int = 10
    frame_size: tuple[int, int] = (320, 240)  # images sent to the proposer
    image_format: str = "jpeg"  # "png" or "jpeg"
    video_size: tuple[int, int] = (320, 240)  # the MP4 for people, and the frames' source
    video_fps: int = 10  # rendering costs ~25 ms a frame on llvmpipe: 10 fps x 10 s = 2.5 s
    axis: str | None = None
    seed: int = 0
    pause_seconds: float = 0.0  # between iterations (the paper slept 60 s for token limits)
    max_total_tokens: int | None = None  # stop before a call once this many tokens were used
    max_total_frames: int | None = None  # images sent over the whole session
    max_reply_tokens: int = 2000
    stop_on_success: bool = True
    nthread: int | None = None
    task_options: dict = field(default_factory=dict)
    planner: dict = field(default_factory=dict)  # every run's planner settings over the task's (RunSpec.planner)

    # may differ on --resume; every other field must match the saved session
    RUNTIME = ("iterations", "pause_seconds", "max_total_tokens", "max_total_frames", "stop_on_success", "nthread")

    def validate(self) -> None:
        get_task_class(self.task)
        score_formula(self.task)  # a task without a score cannot keep a best-so-far
        if not self.description.strip():
            raise ConfigError(
                "--describe must say what the task is, e.g. 'Rotate the ball while ensuring it does not fall down'"
            )
        if self.iterations < 1:
            raise ConfigError(f"iterations must be >= 1 (got {self.iterations})")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < SEED_LIMIT:
            raise ConfigError(f"seed must be an integer from 0 to {SEED_LIMIT - 1} (got {self.seed!r})")
        for name in ("run_seconds", "video_seconds"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise ConfigError(f"{name.replace('_', ' ')} must be a positive number (got {value})")
        if self.video_seconds > self.run_seconds:
            raise ConfigError(f"video seconds ({self.video_seconds:g}) exceed run seconds ({self.run_seconds:g})")
        if self.frames < 0:
            raise ConfigError(f"frames must be >= 0 (got {self.frames})")
        if self.image_format not in ("png", "jpeg"):
            raise ConfigError(f"image format must be png or jpeg (got {self.image_format!r})")
        for name in ("frame_size", "video_size"):
            w, h = getattr(self, name)
            if not (16 <= w <= 4096 and 16 <= h <= 4096):
                raise ConfigError(f"{name.replace('_', ' ')} must be between 16x16 and 4096x4096 (got {w}x{h})")
        task_defaults(self)  # the planner settings: one line for a bad one, before any call

    def to_json(self) -> dict:
        return to_jsonable(asdict(self))

    @classmethod
    def from_json(cls, data: dict) -> AdaptSettings:
        known = {f.name for f in fields(cls)}
        values = {k: v for k, v in data.items() if k in known}
        for name in ("frame_size", "video_size"):
            if name in values:
                values[name] = tuple(values[name])
        return cls(**values)


def task_option_default(task: str, option: str) -> Any:
    params = inspect.signature(get_task_class(task).__init__).parameters
    param = params.get(option)
    return None if param is None or param.default is inspect.Parameter.empty else param.default


def session_options(settings: AdaptSettings) -> dict[str, Any]:
    """The session's task options, the axis (the task's default if not set) included."""
    axis = settings.axis or task_option_default(settings.task, "axis")
    return ({"axis": axis} if axis else {}) | dict(settings.task_options)


def task_defaults(settings: AdaptSettings) -> tuple[CostConfig, SamplingConfig]:
    """The task's default cost for the session's options (rolling: per axis) and the session's
    planner config: the session's planner settings over the task's default; ConfigError (one
    line) for bad ones."""
    cls = get_task_class(settings.task)
    cost, planner = cls.defaults_for(**session_options(settings))
    model = build_scene(SceneOptions(**cls.scene_overrides)).model if settings.planner else None
    return cost, planner_settings(planner, settings.planner, model)  # type: ignore[arg-type]


# --- files ---------------------------------------------------------------------------------------


def _write_text(path: Path, text: str) -> None:
    """Atomic write of text with any API key value from the environment redacted."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(redact(text), encoding="utf-8")
    os.replace(tmp, path)


def _write_json(path: Path, data: Any) -> None:
    _write_text(path, json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n")


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def weights_toml(weights: dict, header: str) -> str:
    lines = [f"# {line}" for line in header.splitlines()] + ["[weights]"]
    for name, value in weights.items():
        lines.append(f"{name} = {toml_value(value, floats=True)}")
    return "\n".join(lines) + "\n"


def iteration_dir(out_dir: Path, i: int) -> Path:
    return out_dir / f"iter_{i:03d}"


def load_history(out_dir: Path) -> list[dict]:
    """The finished iterations, in order; partial ones are removed (they will be redone)."""
    for partial in sorted(out_dir.glob(f"iter_*{PARTIAL_SUFFIX}")):
        shutil.rmtree(partial, ignore_errors=True)
    history = []
    i = 1
    while (iteration_dir(out_dir, i) / RECORD_FILE).is_file():
        history.append(_read_json(iteration_dir(out_dir, i) / RECORD_FILE))
        i += 1
    return history


def best_of(history: list[dict]) -> dict | None:
    scored = [rec for rec in history if rec.get("score") is not None]
    return max(scored, key=lambda rec: rec["score"]) if scored else None


# --- prompts -------------------------------------------------------------------------------------


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


def format_metrics(metrics: dict) -> str:
    return ", ".join(f"{k}={_fmt(v)}" for k, v in metrics.items()) or "(none)"


class Prompts:
    """Builds the texts of one session from the template files."""

    def __init__(self, settings: AdaptSettings) -> None:
        cls = get_task_class(settings.task)
        self.settings = settings
        self.terms = task_terms(settings.task, cls)
        self.ranges = term_ranges(settings.task)
        self.base_cost, planner = task_defaults(settings)
        timestep = SceneOptions().timestep
        s = settings
        planner_name, planner_rule = planner.describe()
        self.system = render_prompt(
            "system.md",
            planner_name=planner_name,
            planner_rule=planner_rule,
            samples=planner.num_samples,
            knots=planner.num_knots,
            horizon=planner.horizon,
            horizon_s=f"{planner.horizon * timestep:g}",
            run_seconds=f"{s.run_seconds:g}",
            video_seconds=f"{s.video_seconds:g}",
        )
        template = render_prompt(
            "weights_template.py.txt",
            task=s.task,
            horizon=planner.horizon,
            terms=weights_template(self.terms, self.base_cost, ranges=self.ranges),
        )
        options = session_options(s)
        axis = options.get("axis")
        notes_file = f"tasks/{cls.prompt_notes}"
        height = s.task_options.get("target_height") or cls.target_default("target_height")
        fill = {"axis": axis or "", "target_height_cm": f"{100 * height:g}" if height else "?"}
        notes = string.Template(prompt_text(notes_file)).safe_substitute(fill).strip()
        known = metric_help()
        lines = [f"- {name}: {known[name]}" for name in known if name in (cls.metric_names or known)]
        lines.append(f"- task score (higher is better): {score_formula(s.task).formula}")
        task_block = render_prompt(
            "task.md",
            description=s.description.strip(),
            task=s.task,
            options=", ".join(f"{k}={v}" for k, v in options.items()) or "default options",
            notes=notes,
            metrics="\n".join(lines),
        )
        self.context = f"```python\n{template}\n```\n\n{task_block}"

    def first(self) -> str:
        return f"{self.context}\n\n{render_prompt('first.md')}"

    def reflection(self, iteration: int, history: list[dict], frame_count: int) -> str:
        s = self.settings
        last = history[-1]
        best = best_of(history)
        reply = last.get("reply") or {}
        criteria = "; ".join(reply.get("success_criteria") or []) or "(none stated: that reply was rejected)"
        rows = []
        for rec in history:
            mark = "*" if best is not None and rec["iteration"] == best["iteration"] else " "
            status = "accepted" if rec["accepted"] else f"rejected, used {rec['weights_source']} weights"
            rows.append(
                f"{mark} iteration {rec['iteration']} ({status}): weights {format_weights(rec['weights'])}\n"
                f"    metrics: {format_metrics(rec['metrics'])}; score {_fmt(rec['score'])}"
            )
        frame_w, frame_h = s.frame_size
        text = render_prompt(
            "reflection.md",
            iteration=iteration,
            previous=last["iteration"],
            run_seconds=f"{s.run_seconds:g}",
            video_seconds=f"{s.video_seconds:g}",
            frame_count=frame_count,
            frame_size=f"{frame_w}x{frame_h}",
            metrics=format_metrics(last["metrics"]),
            term_costs=format_term_costs(last.get("term_costs") or {}),
            score=_fmt(last["score"]),
            score_formula=score_formula(s.task).formula,
            criteria=criteria,
            history="\n".join(rows),
            best_iteration=best["iteration"] if best else "-",
            best_score=_fmt(best["score"]) if best else "-",
        )
        if frame_count == 0:
            text += "\n\n(No frames are attached this time: the frame budget is spent. Judge from the metrics.)"
        return f"{self.context}\n\n{text}"

    def repair(self, reasons: list[str]) -> str:
        return render_prompt("repair.md", reasons="\n".join(f"- {r}" for r in reasons))


def mean_term_costs(per_step: list[dict], terms: tuple[str, ...]) -> dict[str, float]:
    """Mean cost of each term over the executed plans (each plan's cost summed over its horizon)."""
    if not per_step:
        return {}
    return {name: float(np.mean([step.get(name, 0.0) for step in per_step])) for name in terms}


def format_term_costs(costs: dict[str, float]) -> str:
    """``name cost (share%)`` of the terms that cost anything, largest first."""
    total = sum(abs(v) for v in costs.values())
    if not costs or total <= 0:
        return "(not measured)"
    items = sorted(((k, v) for k, v in costs.items() if v), key=lambda kv: -abs(kv[1]))
    return ", ".join(f"{k} {v:.3g} ({100 * abs(v) / total:.0f}%)" for k, v in items)


# --- frames --------------------------------------------------------------------------------------


def encode_frames(frames: list[np.ndarray], settings: AdaptSettings, folder: Path) -> list[ImagePart]:
    """Sample, resize and encode the frames for the proposer; write them to ``folder``."""
    from dexmpc.media.video import encode_jpeg, encode_png, sample_frames  # imageio, only when frames are sent

    folder.mkdir(parents=True, exist_ok=True)
    parts = []
    for k, frame in enumerate(sample_frames(frames, settings.frames)):
        image = Image.fromarray(np.asarray(frame))
        if image.size != tuple(settings.frame_size):
            image = image.resize(settings.frame_size, Image.Resampling.LANCZOS)
        arr = np.asarray(image)
        if settings.image_format == "png":
            data, media, ext = encode_png(arr), "image/png", "png"
        else:
            data, media, ext = encode_jpeg(arr), "image/jpeg", "jpg"
        name = f"frame_{k:02d}.{ext}"
        (folder / name).write_bytes(data)
        parts.append(ImagePart(data=data, media_type=media, name=f"frames/{name}"))
    return parts


def load_frames(folder: Path, record: dict) -> list[ImagePart]:
    parts = []
    for name in record.get("frames", []):
        path = folder / name
        media = "image/png" if path.suffix == ".png" else "image/jpeg"
        parts.append(ImagePart(data=path.read_bytes(), media_type=media, name=name))
    return parts


def frame_strip(frames: list[np.ndarray], height: int = 120) -> Image.Image | None:
    if not frames:
        return None
    images = [Image.fromarray(np.asarray(f)) for f in frames]
    scaled = [im.resize((max(1, round(im.width * height / im.height)), height)) for im in images]
    strip = Image.new("RGB", (sum(im.width for im in scaled), height))
    x = 0
    for im in scaled:
        strip.paste(im, (x, 0))
        x += im.width
    return strip


# --- the loop ------------------------------------------------------------------------------------

Progress = Callable[[str], None]


@dataclass
class Proposal:
    weights: dict
    source: str  # "reply", "repair", "previous", "baseline"
    accepted: bool
    reasons: list[str]
    reply: dict | None
    completions: list[Completion]
    propose_s: float
    frames_sent: int


class Adaptation:
    """One session in ``out_dir``: create or resume, then `run` it."""

    def __init__(
        self,
        settings: AdaptSettings,
        provider: Provider,
        out_dir: str | Path,
        *,
        resume: bool = False,
        progress: Progress | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        settings.validate()
        self.settings = settings
        self.provider = provider
        self.out_dir = Path(out_dir)
        self.progress = progress or (lambda _msg: None)
        self.sleep = sleep
        self.prompts = Prompts(settings)
        self.terms = self.prompts.terms
        self._open(resume)
        self.history = load_history(self.out_dir)

    # -- session -------------------------------------------------------------------------------

    def _session(self) -> dict:
        return {
            "format": FORMAT_VERSION,
            "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "settings": self.settings.to_json(),
            "proposer": {**self.provider.describe(), "label": self.provider.label},
            "terms": list(self.terms),
        }

    def _open(self, resume: bool) -> None:
        session_path = self.out_dir / SESSION_FILE
        if session_path.is_file():
            if not resume:
                raise ConfigError(
                    f"{self.out_dir} already holds an adaptation session; pass --resume to continue it "
                    "or choose another --out"
                )
            saved = _read_json(session_path)
            check_resume(saved, self.settings, self.provider)
            session = dict(saved)
            session["settings"] = self.settings.to_json()  # runtime knobs may change
            session["resumed"] = [*saved.get("resumed", []), dt.datetime.now(dt.UTC).isoformat(timespec="seconds")]
            _write_json(session_path, session)
            return
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise ConfigError(f"{self.out_dir} is not a folder; choose another --out")
        if self.out_dir.exists():
            others = [p.name for p in self.out_dir.iterdir() if p.name not in UNSTARTED_LEFTOVERS]
            if others:
                raise ConfigError(f"{self.out_dir} is not empty and holds no adaptation session; choose another --out")
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create {self.out_dir}: {exc.strerror or exc}") from None
        (self.out_dir / (SESSION_FILE + ".tmp")).unlink(missing_ok=True)  # the partial goes in load_history
        # session.json is written when iteration 1 is checkpointed (`started`): a session whose first
        # run fails leaves no marker that would block the next attempt in the same folder

    @property
    def started(self) -> bool:
        """Whether the session holds a finished iteration (and so can be resumed)."""
        return (self.out_dir / SESSION_FILE).is_file()

    # -- one proposal ----------------------------------------------------------------------------

    def _context(self) -> dict:
        return {
            "task": self.settings.task,
            "terms": list(self.terms),
            "baseline": baseline_weights(self.terms),
            "history": [
                {k: rec[k] for k in ("iteration", "weights", "metrics", "score", "accepted")} for rec in self.history
            ],
        }

    def _frames_budget(self, wanted: int) -> int:
        budget = self.settings.max_total_frames
        if budget is None:
            return wanted
        return max(0, min(wanted, budget - self.frames_sent()))

    def frames_sent(self) -> int:
        return sum(int(rec.get("frames_sent", 0)) for rec in self.history)

    def tokens_used(self) -> int:
        return sum(int(rec.get("tokens", {}).get("total", 0)) for rec in self.history)

    def _request(self, iteration: int) -> Request:
        s = self.settings
        if not self.history:
            user, images = self.prompts.first(), []
        else:
            last = self.history[-1]
            images = load_frames(iteration_dir(self.out_dir, last["iteration"]), last)
            images = images[: self._frames_budget(len(images))]
            user = self.prompts.reflection(iteration, self.history, len(images))
        return Request(
            system=self.prompts.system,
            user_text=user,
            images=images,
            terms=self.terms,
            ranges=self.prompts.ranges,
            max_tokens=s.max_reply_tokens,
            context=self._context(),
        )

    def _ask(self, request: Request, folder: Path, prefix: str) -> tuple[Completion, ParsedReply]:
        """One call: write the request and the (cut) reply, validate the reply."""
        _write_json(folder / f"{prefix}request.json", {"proposer": self.provider.label, **request.record()})
        completion = self.provider.complete(request)
        _write_text(folder / f"{prefix}reply.txt", cut_reply(completion.text, MAX_STORED_REPLY))
        if completion.problem is not None:
            return completion, ParsedReply(None, [completion.problem])
        return completion, parse_reply(completion.text, self.terms, self.prompts.ranges)

    def _propose(self, iteration: int, folder: Path) -> Proposal:
        start = time.perf_counter()
        request = self._request(iteration)
        completion, parsed = self._ask(request, folder, "")
        completions = [completion]
        reasons: list[str] = []
        source = "reply"
        if not parsed.accepted:
            reasons = [f"reply: {r}" for r in parsed.reasons]
            self.progress(f"iteration {iteration}: reply rejected ({'; '.join(parsed.reasons)}); asking for a repair")
            repair = Request(
                system=request.system,
                user_text=request.user_text,
                images=[],  # the repair is about the format; the frames are not sent again
                terms=self.terms,
                ranges=request.ranges,
                max_tokens=request.max_tokens,
                prior_reply=cut_reply(completion.text, MAX_ECHOED_REPLY),
                repair_text=self.prompts.repair(parsed.reasons),
                context=request.context,
            )
            repaired, parsed = self._ask(repair, folder, "repair_")
            completions.append(repaired)
            source = "repair"
            if not parsed.accepted:
                reasons += [f"repair: {r}" for r in parsed.reasons]
                if completion.problem is not None and repaired.problem is not None:
                    # nothing a model could fix: the server at the URL does not answer in the protocol
                    raise ProviderError(f"{self.provider.name}: two unreadable replies in a row ({repaired.problem})")
        elapsed = time.perf_counter() - start
        if parsed.accepted:
            data = parsed.reply.model_dump()  # type: ignore[union-attr]
            weights = data.pop("weights")
            return Proposal(weights, source, True, reasons, data, completions, elapsed, len(request.images))
        if self.history:
            weights, source = dict(self.history[-1]["weights"]), "previous"
        else:
            weights, source = baseline_weights(self.terms), "baseline"
        self.progress(f"iteration {iteration}: repair rejected too; keeping the {source} weights")
        return Proposal(weights, source, False, reasons, None, completions, elapsed, len(request.images))

    # -- one run -----------------------------------------------------------------------------------

    def _run(self, weights: dict, folder: Path) -> tuple[dict, list[np.ndarray], dict, dict]:
        s = self.settings
        cost = merged_cost(weights, self.prompts.base_cost)
        keep = math.ceil(s.video_seconds * s.video_fps) + 1
        start = time.perf_counter()
        spec = RunSpec(
            s.task,
            axis=s.axis,
            duration=s.run_seconds,
            seed=s.seed,
            cost=cost,
            keep_frames=keep,
            video_path=folder / "video.mp4",
            video_size=tuple(s.video_size),
            video_fps=s.video_fps,
            record_from_s=max(0.0, s.run_seconds - s.video_seconds),
            nthread=s.nthread,
            task_options=dict(s.task_options),
            planner=dict(s.planner),
        )
        result, log = run_task(spec)
        total = time.perf_counter() - start
        render = float(result["timing"].get("render_s") or 0.0)
        loop_wall = float(result["timing"]["wall_time_s"])
        timing = {
            "run_s": loop_wall - render,  # planning + simulation
            "render_s": render,  # offscreen rendering + MP4 frame writes
            "setup_close_s": total - loop_wall,  # scene build, renderer setup, MP4 finalise
        }
        return result, log.frames, timing, mean_term_costs(getattr(log, "term_costs", []), self.terms)

    # -- the loop ------------------------------------------------------------------------------------

    def run(self) -> dict:
        """Run the remaining iterations; return the summary (also in summary.json)."""
        s = self.settings
        stop_reason = None
        if (self.out_dir / STOP_FILE).is_file():
            stop_reason = _read_json(self.out_dir / STOP_FILE).get("reason")
        while stop_reason is None and len(self.history) < s.iterations:
            iteration = len(self.history) + 1
            if s.max_total_tokens is not None and self.tokens_used() >= s.max_total_tokens:
                stop_reason = f"token budget spent ({self.tokens_used()} >= {s.max_total_tokens})"
                break
            if self.history and s.pause_seconds > 0:
                self.progress(f"pausing {s.pause_seconds:g} s before iteration {iteration}")
                self.sleep(s.pause_seconds)
            stop_reason = self._iteration(iteration)
        if stop_reason is None:
            stop_reason = f"{len(self.history)} of {s.iterations} iterations done"
        summary = self.write_summary(stop_reason)
        return summary

    def _iteration(self, iteration: int) -> str | None:
        final = iteration_dir(self.out_dir, iteration)
        folder = final.with_name(final.name + PARTIAL_SUFFIX)
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        self.progress(f"iteration {iteration}: asking {self.provider.label}")
        proposal = self._propose(iteration, folder)
        reply = proposal.reply or {}
        if self.history and proposal.accepted and reply.get("previous_run_succeeded") and self.settings.stop_on_success:
            reason = f"the proposer judged iteration {self.history[-1]['iteration']} a success"
            _write_json(
                self.out_dir / STOP_FILE,
                {"reason": reason, "judged_iteration": self.history[-1]["iteration"], "reply": reply},
            )
            shutil.rmtree(folder, ignore_errors=True)
            self.progress(reason)
            return reason
        self.progress(
            f"iteration {iteration}: running {self.settings.run_seconds:g} s with {format_weights(proposal.weights)}"
        )
        cpu0 = _cpu_seconds()
        result, frames, run_timing, term_costs = self._run(proposal.weights, folder)
        t0 = time.perf_counter()
        parts = encode_frames(frames, self.settings, folder / "frames")
        strip = frame_strip([np.asarray(Image.open(folder / p.name)) for p in parts])
        if strip is not None:
            strip.save(folder / "strip.jpg", quality=85)
        encode_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        metrics = result["metrics"]
        score = task_score(self.settings.task, metrics)
        best = best_of([*self.history, {"iteration": iteration, "score": score}])
        completions = proposal.completions
        tokens_in = sum(int(c.input_tokens or 0) for c in completions)
        tokens_out = sum(int(c.output_tokens or 0) for c in completions)
        record = {
            "iteration": iteration,
            "weights": proposal.weights,
            "weights_source": proposal.source,
            "accepted": proposal.accepted,
            "rejection_reasons": proposal.reasons,
            "repaired": len(completions) > 1,
            "reply": proposal.reply,
            "metrics": metrics,
            "term_costs": term_costs,
            "score": score,
            "best_so_far": {"iteration": best["iteration"], "score": best["score"]} if best else None,
            "tokens": {"input": tokens_in, "output": tokens_out, "total": tokens_in + tokens_out},
            "frames_sent": proposal.frames_sent,
            "frames": [p.name for p in parts],
            "video": "video.mp4" if result.get("video") else None,
            "strip": "strip.jpg" if strip is not None else None,
            "proposer_calls": [c.record() for c in completions],
            "timing": {"propose_s": proposal.propose_s, **run_timing, "encode_s": encode_s},
        }
        _write_json(folder / "result.json", result)
        _write_text(
            folder / "weights.toml", weights_toml(proposal.weights, f"iteration {iteration}, score {score:.4f}")
        )
        record["timing"]["checkpoint_s"] = time.perf_counter() - t0
        timing = record["timing"]
        timing["ours_s"] = (
            timing["run_s"] + timing["render_s"] + timing["setup_close_s"] + encode_s + timing["checkpoint_s"]
        )
        timing["ours_cpu_s"] = _cpu_seconds() - cpu0  # all threads and the ffmpeg child: load-independent
        _write_json(folder / RECORD_FILE, record)
        if not self.started:
            _write_json(self.out_dir / SESSION_FILE, self._session())
        os.replace(folder, final)  # the iteration is finished only from here on
        self.history.append(record)
        t0 = time.perf_counter()
        self.write_summary(None)
        self.progress(
            f"iteration {iteration}: score {score:.4f} ({format_metrics(metrics)}); "
            f"ours {timing['ours_s']:.1f} s (report {time.perf_counter() - t0:.1f} s)"
        )
        return None

    def write_summary(self, stop_reason: str | None) -> dict:
        best = best_of(self.history)
        summary = {
            "format": FORMAT_VERSION,
            "task": self.settings.task,
            "description": self.settings.description,
            "proposer": {**self.provider.describe(), "label": self.provider.label},
            "score_formula": score_formula(self.settings.task).formula,
            "settings": self.settings.to_json(),
            "finished": stop_reason is not None,
            "stop_reason": stop_reason,
            "best": None
            if best is None
            else {"iteration": best["iteration"], "score": best["score"], "weights": best["weights"]},
            "tokens_used": self.tokens_used(),
            "frames_sent": self.frames_sent(),
            "iterations": [
                {
                    "iteration": rec["iteration"],
                    "weights": rec["weights"],
                    "weights_source": rec["weights_source"],
                    "metrics": rec["metrics"],
                    "score": rec["score"],
                    "accepted": rec["accepted"],
                    "rejection_reasons": rec["rejection_reasons"],
                    "timing": rec["timing"],
                }
                for rec in self.history
            ],
        }
        _write_json(self.out_dir / SUMMARY_FILE, summary)
        if best is not None:
            header = f"best weights of {self.out_dir.name}: iteration {best['iteration']}, score {best['score']:.4f}"
            _write_text(self.out_dir / "best_weights.toml", weights_toml(best["weights"], header))
        write_report(self.out_dir, summary, self.history)
        return summary


def _cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def check_resume(saved: dict, settings: AdaptSettings, provider: Provider) -> None:
    """ConfigError when the session on disk is not the one these settings describe."""
    if saved.get("format") != FORMAT_VERSION:
        raise ConfigError(f"the session was written by another format version ({saved.get('format')})")
    old = {"planner": {}, **saved.get("settings", {})}  # a session from before planner settings: the task's
    new = settings.to_json()
    diffs = [
        f"{k} ({old.get(k)!r} there, {new[k]!r} now)"
        for k in new
        if k not in AdaptSettings.RUNTIME and k in old and old[k] != new[k]
    ]
    prop = saved.get("proposer", {})
    for key in ("provider", "model"):
        if prop.get(key) != provider.describe().get(key):
            diffs.append(f"{key} ({prop.get(key)!r} there, {provider.describe().get(key)!r} now)")
    if diffs:
        raise ConfigError("cannot resume: the session differs in " + "; ".join(diffs))


def resume_settings(out_dir: str | Path, given: dict) -> AdaptSettings:
    """The saved session's settings, with the explicitly given values over them.

    Settings that define the session must match when given (checked when the loop opens it).
    """
    path = Path(out_dir) / SESSION_FILE
    if not path.is_file():
        raise ConfigError(f"nothing to resume: {path} does not exist")
    saved = AdaptSettings.from_json(_read_json(path).get("settings", {}))
    values = asdict(saved)
    values.update({k: v for k, v in given.items() if v is not None})
    return AdaptSettings(**values)
