"""`dexmpc gui`: a task's closed loop in real time with a viser page to watch and steer it.

Three threads: the control loop (ClosedLoop.run_realtime, with its planner thread), viser's
server, and the view thread, which draws the plant's latest geom poses at up to VIEW_HZ and
refreshes the readouts and plots. The control loop only copies the poses and a plot sample at each
step; what the page asks of the loop (reset, re-place or throw the ball, a new planner, another
task) is queued and done by the control loop's thread between steps. Weights reach the planner
through Task.set_cost, which the objective applies from the planner's next cost evaluation.
"""

from __future__ import annotations

import errno
import math
import queue
import socket
import threading
import time as wallclock
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np

from dexmpc.cost.weights import TERM_NAMES, ConfigError, CostConfig
from dexmpc.gui.controls import (
    SLIDER_STEPS,
    Control,
    planner_controls,
    weight_controls,
    weight_value,
    with_weight,
)
from dexmpc.gui.plots import LivePlots
from dexmpc.gui.recording import Recording
from dexmpc.gui.scene_view import SceneView, geom_poses
from dexmpc.planners.registry import PlannerError, planner_config, planner_names
from dexmpc.planners.sampling import SamplingConfig
from dexmpc.plants.base import ScenarioUnavailable
from dexmpc.runtime.closed_loop import CONTROL_HZ
from dexmpc.runtime.episode import closed_loop, prepare
from dexmpc.runtime.outputs import toml_value, write_text_atomic
from dexmpc.runtime.spec import RunSpec
from dexmpc.tasks.base import EpisodeLog, TaskError
from dexmpc.tasks.registry import get_task_class, task_names
from dexmpc.text import one_line

VIEW_HZ = 30.0  # the 3D view's update rate, at most
READOUT_EVERY = 6  # view updates per readout and plot refresh (5 Hz)
METRICS_EVERY_S = 1.0  # the task's metrics so far, recomputed this often
RTF_WINDOW = 30  # control steps the real-time factor is measured over (1 s)
HOLD_POLL_S = 0.02  # a paused loop looks for a step or a request this often


class _Restart(Exception):
    """Raised in the control loop's thread: run_realtime ends and starts a new episode."""


class _Stop(Exception):
    """Raised in the control loop's thread: the GUI is closing."""


class _Switch(Exception):
    """Raised in the control loop's thread: run_realtime ends and the session loads `spec`."""

    def __init__(self, spec: RunSpec) -> None:
        super().__init__(spec.task)
        self.spec = spec


def check_bindable(host: str, port: int) -> None:
    """ConfigError (one line) if `host`:`port` cannot be bound now (a port in use, a host that is
    not this machine's); viser itself would quietly move to another port."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ConfigError(f"--host {host}: cannot resolve it ({exc.strerror})") from None
    family, _, _, _, address = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        try:
            probe.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise ConfigError(f"--port {port}: already in use on {host}; choose another") from None
            raise ConfigError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None


def _remove_controls(controls: dict[str, dict]) -> None:
    """Take the page's elements of `controls` (name -> _add_control's handles) off the page."""
    for handles in controls.values():
        for key in ("slider", "number", "auto"):
            if key in handles:
                handles[key].remove()


class GuiSession:
    """The loop, the server and their controls. `start()` returns once the page is served."""

    def __init__(self, spec: RunSpec, host: str = "127.0.0.1", port: int = 8080) -> None:
        check_bindable(host, port)
        self._load_run(spec)  # bad settings fail here, before a server starts
        self._actions: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._running = threading.Event()  # set: running; clear: paused
        self._running.set()
        self._step_once = threading.Event()
        self._holding = threading.Event()  # set while the paused loop holds the plant still
        self._stop = False
        self._view_lock = threading.Lock()  # the view and the loop it shows, swapped as one on a switch
        self.view_updates = 0  # the 3D view's updates so far (benchmarks read it)
        self.recording: Recording | None = None  # the newest "record" (its status stays on the page)
        self.error: BaseException | None = None
        self.message = ""
        self._stopped = threading.Event()
        import viser  # deferred: the gui extra

        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        if self.server.get_port() != port:  # taken between the check and the bind
            self.server.stop()
            raise ConfigError(f"--port {port}: already in use on {host}; choose another")
        self.host, self.port = host, port
        self._build_fixed()
        self._build_for_run()
        self._threads = [
            threading.Thread(target=self._control, name="dexmpc-gui-control", daemon=True),
            threading.Thread(target=self._view, name="dexmpc-gui-view", daemon=True),
        ]

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def start(self) -> GuiSession:
        for thread in self._threads:
            thread.start()
        return self

    # --- the run: built from a spec, swapped on a switch ------------------------------------

    def _load_run(self, spec: RunSpec) -> None:
        run = prepare(spec)
        loop = closed_loop(run, spec)
        self.spec, self.run, self.task, self.loop = spec, run, run.task, loop
        self._pending_planner: SamplingConfig | None = None
        self._latest = (geom_poses(run.plant.data), self._hand_site(run.plant.data))  # swapped whole
        self._clock: list[tuple[float, float]] = []  # (plant time, wall time) of the recent steps

    def _hand_site(self, data: mujoco.MjData) -> np.ndarray:
        site = self.run.plant.model.site("ball_target").id
        return np.concatenate([data.site_xpos[site], data.site_xmat[site]])

    # --- the control loop's side ------------------------------------------------------------

    def _on_step(self, plant: object, now: float) -> None:
        self._latest = (geom_poses(plant.data), self._hand_site(plant.data))
        loop = self.loop
        self._clock = [*self._clock[-RTF_WINDOW:], (now, wallclock.perf_counter())]
        terms = loop.log.term_costs[-1] if loop.log.term_costs else {}
        plan_s = loop.plan_times[-1] if loop.plan_times else 0.0
        iterations = loop.steps["iterations"][-1] if loop.steps["iterations"] else 0.0
        self.plots.add(now, terms, plan_s, iterations, self.real_time_factor())
        recording = self.recording
        if recording is not None and not recording.full:
            recording.add(now, plant.data.qpos)
            if recording.full:
                recording.write_async()
        self._do_requests()

    def _do_requests(self) -> None:
        """What the page asked for, in the order asked; in the control loop's thread."""
        if self._stop:
            raise _Stop
        while True:
            try:
                action = self._actions.get_nowait()
            except queue.Empty:
                return
            try:
                action()
            except (ConfigError, TaskError, PlannerError, ScenarioUnavailable, ValueError) as exc:
                self._say(f"refused: {one_line(exc)}")

    def _hold(self) -> float:
        """Paused: wait (doing requests) until resumed or asked for one step; the seconds held."""
        if self._running.is_set():
            return 0.0
        t0 = wallclock.perf_counter()
        self._holding.set()
        try:
            while not self._running.is_set() and not self._step_once.is_set():
                self._do_requests()
                wallclock.sleep(HOLD_POLL_S)
        finally:
            self._holding.clear()
        self._step_once.clear()
        self._clock = []  # the pause is no time the plant fell behind
        return wallclock.perf_counter() - t0

    def _control(self) -> None:
        try:
            while not self._stop:
                try:
                    self.plots.clear()
                    self.loop.run_realtime(math.inf, on_step=self._on_step, hold=self._hold)
                except _Restart:
                    continue
                except _Switch as switch:
                    self._switch(switch.spec)
                except _Stop:
                    break
        except BaseException as exc:  # reported by wait() and on the page
            self.error = exc
            self._say(f"stopped: {one_line(exc)}")
        finally:
            self._stopped.set()

    def _switch(self, spec: RunSpec) -> None:
        """Load `spec` (another task, axis or plant setting); on bad settings keep the run there was."""
        old = self.loop
        self._finish_recording()  # what it has of the old run; the next run's plant may differ
        with self._view_lock:
            try:
                self._load_run(spec)
            except (ConfigError, TaskError, PlannerError, ValueError) as exc:
                self._say(f"refused: {one_line(exc)}")
                self._task_choice.value = self.spec.task
                return
            self._remove_run_controls()
            self.scene_view.remove()
            self._build_for_run()
            self._planner_choice.value = self.loop.planner.config.name
        old.close()
        self._say(f"loaded {self._run_name()}")

    def _run_name(self) -> str:
        axis = getattr(self.task, "axis_name", None)
        return self.spec.task + (f" {axis}" if axis else "")

    # --- the page: what stays, what each run builds ---------------------------------------

    def _build_fixed(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Run"):
            self._task_choice = gui.add_dropdown("task", task_names(), initial_value=self.spec.task)
            self._task_choice.on_update(lambda _: self.select_task(self._task_choice.value))
            self._option_box = gui.add_folder("task options")
            planner = self.loop.planner.config.name
            self._planner_choice = gui.add_dropdown("planner", planner_names(), initial_value=planner)
            self._planner_choice.on_update(lambda _: self.select_planner(self._planner_choice.value))
            self._pause = gui.add_button("Pause")
            self._pause.on_click(lambda _: self.toggle_pause())
            gui.add_button("Step").on_click(lambda _: self.step())
            gui.add_button("Reset").on_click(lambda _: self.request_reset())
            gui.add_button("Re-place the ball").on_click(lambda _: self.request_replace_ball())
            self._scenario_box = gui.add_folder("scenario", visible=False)  # shown for a task with actions
            self._status = gui.add_markdown("")
        with gui.add_folder("Plots"):
            self.plots = LivePlots(gui)
        with gui.add_folder("Readouts"):
            self._readouts = gui.add_markdown("")
        self._weights_box = gui.add_folder("Cost weights")
        with self._weights_box:
            self._save_path = gui.add_text("File", "gui_weights.toml")
            gui.add_button("Save weights").on_click(lambda _: self._save_clicked())
        self._planner_box = gui.add_folder("Planner")
        with gui.add_folder("Record", expand_by_default=False):
            self._record_seconds = gui.add_number("seconds", 10.0, min=0.1, max=120.0, step=0.1)
            self._record_path = gui.add_text("video file", "gui_recording.mp4")
            gui.add_button("Record").on_click(lambda _: self._record_clicked())
        self._camera_on_hand()

    def _camera_on_hand(self) -> None:
        # 25 cm from the ball's resting point, from the side and above
        rest = np.asarray(self.run.scene.ball_rest_pos, dtype=float)
        camera = self.server.initial_camera
        camera.look_at = tuple(rest)
        camera.position = tuple(rest + np.array([0.18, -0.14, 0.12]))
        camera.up = (0.0, 0.0, 1.0)

    def _build_for_run(self) -> None:
        """The scene and the controls that depend on the run: geoms, task options, scenario
        actions, weights, planner parameters."""
        gui, scene = self.server.gui, self.server.scene
        self.scene_view = SceneView(scene, self.run.plant.model)
        self._in_hand = scene.add_icosphere("/target/in_hand", 0.004, (0, 200, 0))
        self._target = scene.add_frame("/target/orientation", axes_length=0.03, axes_radius=0.0015)
        self._draw()
        self._run_handles: list = []
        with self._option_box:
            for option, choices in get_task_class(self.spec.task).option_choices.items():
                current = str(getattr(self.task, f"{option}_name", getattr(self.task, option, choices[0])))
                choice = gui.add_dropdown(option, tuple(map(str, choices)), initial_value=current)
                choice.on_update(lambda _, o=option, c=choice: self.select_task_option(o, c.value))
                self._run_handles.append(choice)
        self._scenario_box.visible = bool(self.task.scenario_actions)
        with self._scenario_box:
            for action in self.task.scenario_actions:
                button = gui.add_button(action.capitalize())
                button.on_click(lambda _, a=action: self.request_scenario_action(a))
                self._run_handles.append(button)
        self.weights = weight_controls(self.spec.task, self.task.cost)
        with self._weights_box:
            self.weight_handles = {c.name: self._add_control(c, weight_value(self.task.cost, c)) for c in self.weights}
        self._build_planner_controls()

    def _build_planner_controls(self) -> None:
        _remove_controls(getattr(self, "planner_handles", {}))
        config = self.loop.planner.config
        self.planner_params = planner_controls(config)
        with self._planner_box:
            self.planner_handles = {c.name: self._add_control(c, getattr(config, c.name)) for c in self.planner_params}

    def _remove_run_controls(self) -> None:
        for handle in self._run_handles:
            handle.remove()
        _remove_controls(self.weight_handles)

    def _add_control(self, control: Control, value: float | None) -> dict:
        """A slider (log10 of the value on a log scale) and a typed value, kept in step; for an
        optional parameter a checkbox too (off: None, e.g. mppi's adapted temperature)."""
        gui = self.server.gui
        low, high = control.slider_range
        label = control.name + (" (log10)" if control.log else "")
        shown = control.low if value is None else value
        step = 1.0 if control.integer and not control.log else (high - low) / SLIDER_STEPS
        slider = gui.add_slider(label, low, high, step, control.to_slider(shown))
        number = gui.add_number(control.name, shown, step=1 if control.integer else None)
        handles: dict = {"slider": slider, "number": number, "syncing": False}
        if control.optional:
            handles["auto"] = gui.add_checkbox(f"{control.name}: fixed", value is not None)

            def from_checkbox(_event: object) -> None:
                if not handles["syncing"]:
                    self._apply(control, number.value, handles)

            handles["auto"].on_update(from_checkbox)

        def from_slider(_event: object) -> None:
            if not handles["syncing"]:
                self._apply(control, control.from_slider(slider.value), handles)

        def from_number(_event: object) -> None:
            if not handles["syncing"]:
                self._apply(control, number.value, handles)

        slider.on_update(from_slider)
        number.on_update(from_number)
        return handles

    def _apply(self, control: Control, value: float, handles: dict) -> None:
        if control.optional and not handles["auto"].value:
            value = None
        try:
            applied = self.set_weight(control, value) if control.term else self.set_planner(control, value)
            self._say("")
        except (ConfigError, PlannerError, ValueError) as exc:
            applied = self.weight(control) if control.term else getattr(self.planner_settings, control.name)
            self._say(f"refused: {one_line(exc)}")
        handles["syncing"] = True
        try:
            shown = control.low if applied is None else applied
            handles["number"].value = shown
            handles["slider"].value = control.to_slider(shown)
            if "auto" in handles:
                handles["auto"].value = applied is not None
        finally:
            handles["syncing"] = False

    def _say(self, text: str) -> None:
        self.message = text
        if hasattr(self, "_status"):
            self._status.content = text

    # --- what the controls do (also called by tests and scripts) ----------------------------

    def weight(self, control: Control) -> float:
        return weight_value(self.task.cost, control)

    def set_weight(self, control: Control, value: float) -> float:
        """The planner's weight set to `value` from its next cost evaluation on; ConfigError out of bounds."""
        self.task.set_cost(with_weight(self.task.cost, control, value))
        return self.weight(control)

    def planner_config_with(self, name: str, value: float | None) -> SamplingConfig:
        """The planner's settings with parameter `name` set; ConfigError (one line) if invalid."""
        try:
            return planner_config({name: value}, self.planner_settings)
        except ValueError as exc:  # pydantic's ValidationError and PlannerError are ValueErrors
            raise ConfigError(f"{name}: {one_line(exc)}") from None

    def set_planner(self, control: Control, value: float | None) -> float | None:
        """The planner's parameter set from its next iteration on (done by the control loop's
        thread); ConfigError (one line) out of bounds or not valid with the others."""
        value = None if value is None else control.check(value)
        config = self.planner_config_with(control.name, value)
        self._actions.put(lambda: self.loop.replace_planner(config))
        self._pending_planner = config
        return value

    @property
    def planner_settings(self) -> SamplingConfig:
        """The planner config the loop runs, or the newest one it has been asked to run next."""
        return self._pending_planner or self.loop.planner.config

    def select_planner(self, name: str) -> None:
        """Another planner (ps, mppi, cem), keeping K, T, knots, order and sigma; its parameter
        controls replace the old ones."""
        if name == self.planner_settings.name:
            return
        config = planner_config({"name": name}, self.planner_settings)
        self._pending_planner = config

        def swap() -> None:
            self.loop.replace_planner(config)
            self._build_planner_controls()
            self._say(f"planner {name}")

        self._actions.put(swap)

    def select_task(self, task: str) -> None:
        """Another task, with its own defaults (weights, planner, options): a new episode."""
        if task != self.spec.task:
            self._switch_to(replace(self.spec, task=task, axis=None, weights_path=None, cost=None, planner={},
                                    task_options={}))  # fmt: skip

    def select_task_option(self, option: str, value: str) -> None:
        """A task option with choices (rolling's axis): a new episode with that option."""
        if option == "axis":
            self._switch_to(replace(self.spec, axis=value))
        else:
            self._switch_to(replace(self.spec, task_options={**self.spec.task_options, option: value}))

    def _switch_to(self, spec: RunSpec) -> None:
        def switch() -> None:
            raise _Switch(spec)

        self._actions.put(switch)

    def toggle_pause(self) -> None:
        if self._running.is_set():
            self._running.clear()
            self._pause.label = "Resume"
        else:
            self._running.set()
            self._pause.label = "Pause"

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    @property
    def holding(self) -> bool:
        """Paused, and the control period under way when it paused is done: the plant stands still."""
        return self._holding.is_set()

    def step(self) -> None:
        """Paused: advance one control period (1/30 s) and hold again."""
        if self.paused:
            self._step_once.set()

    def request_reset(self) -> None:
        def reset() -> None:
            raise _Restart

        self._actions.put(reset)

    def request_replace_ball(self) -> None:
        self._actions.put(lambda: self.loop.replace_ball())

    def request_scenario_action(self, name: str) -> None:
        """The task's scenario action `name` (catching: "throw") at the next step."""
        self._actions.put(lambda: self.loop.scenario_action(name))

    def record(self, seconds: float, path: str | Path) -> Recording:
        """An MP4 of the plant over the next `seconds` of its time (written when they are in, in a
        low-priority thread); ConfigError (one line) for bad settings or while one is being made."""
        if self.recording is not None and not self.recording.done:
            raise ConfigError(f"a recording is under way ({self.recording.status})")
        self.recording = Recording(self.run.plant.model, seconds, path)
        return self.recording

    def _record_clicked(self) -> None:
        try:
            self._say(self.record(self._record_seconds.value, self._record_path.value).status)
        except ConfigError as exc:
            self._say(f"not recording: {one_line(exc)}")

    def _finish_recording(self) -> None:
        """A recording under way is written with the frames it has."""
        recording = self.recording
        if recording is not None and not recording.full and recording.frame_count:
            recording.write_async()  # the frames kept so far

    def save_weights(self, path: str | Path) -> Path:
        """The current weights as a TOML file `dexmpc run --weights` loads (written atomically),
        with a [planner] table of what the GUI changed in the planner's settings."""
        cost: CostConfig = self.task.cost
        lines = [
            f"# Weights set in `dexmpc gui {self.spec.task}`.",
            f"# Use: dexmpc run {self.spec.task} --weights {Path(path).name}",
            "",
            "[weights]",
            *(f"{name} = {toml_value(getattr(cost.weights, name), floats=True)}" for name in TERM_NAMES),
        ]
        now, start = self.planner_settings.model_dump(), self.run.planner.model_dump()
        changed = {k: v for k, v in now.items() if v != start[k] and v is not None}
        if changed:
            changed = {"name": now["name"], **changed}
            lines += ["", "[planner]", *(f"{k} = {toml_value(v)}" for k, v in changed.items())]
        return write_text_atomic(path, "\n".join(lines) + "\n")

    def _save_clicked(self) -> None:
        try:
            self._say(f"saved {self.save_weights(self._save_path.value)}")
        except ConfigError as exc:
            self._say(f"not saved: {exc}")

    # --- the view thread --------------------------------------------------------------------

    def _draw(self) -> None:
        poses, site = self._latest
        targets = self.task.targets
        hand_to_world = site[3:].reshape(3, 3)
        hand_quat = np.zeros(4)
        mujoco.mju_mat2Quat(hand_quat, site[3:])
        target_quat = np.zeros(4)
        mujoco.mju_mulQuat(target_quat, hand_quat, np.asarray(targets.ball_quat, dtype=float))
        in_hand = site[:3] + hand_to_world @ np.asarray(targets.in_hand_point, dtype=float)
        with self.server.atomic():
            self.scene_view.update(*poses)
            self._in_hand.position = in_hand
            self._target.position, self._target.wxyz = in_hand, target_quat

    def _view(self) -> None:
        period = 1.0 / VIEW_HZ
        metrics: dict = {}
        next_metrics = 0.0
        while not self._stopped.is_set():
            t0 = wallclock.perf_counter()
            with self._view_lock:  # not while a switch swaps the run and its view
                self._draw()
                self.view_updates += 1
            if self.view_updates % READOUT_EVERY == 0:
                if t0 >= next_metrics:
                    metrics, next_metrics = self.metrics_so_far(), t0 + METRICS_EVERY_S
                self._readouts.content = self.readout_text(metrics)
                self.plots.refresh(self.loop.horizon_terms, self.loop.planner.dt)
            wallclock.sleep(max(0.0, period - (wallclock.perf_counter() - t0)))

    def metrics_so_far(self) -> dict:
        log = self.loop.log
        n = len(log.times)
        if n < 2:
            return {}
        snapshot = EpisodeLog(log.times[:n], log.sensordata[:n], log.term_costs[:n], list(log.drop_times))
        return self.task.metrics(snapshot, snapshot.times[-1] - snapshot.times[0])

    def iterations_per_second(self) -> float:
        recent = self.loop.steps["iterations"][-round(CONTROL_HZ) :]
        return float(np.mean(recent)) * CONTROL_HZ if recent else 0.0

    def real_time_factor(self) -> float:
        """Plant seconds per wall second over the last second of steps (pauses left out)."""
        clock = self._clock
        if len(clock) < 2 or clock[-1][1] <= clock[0][1]:
            return 0.0
        return (clock[-1][0] - clock[0][0]) / (clock[-1][1] - clock[0][1])

    def readout_text(self, metrics: dict) -> str:
        terms = self.loop.log.term_costs[-1] if self.loop.log.term_costs else {}
        rows = [f"| {name} | {value:.4g} |" for name, value in terms.items() if value]
        total = sum(terms.values()) if terms else 0.0
        paused = " (paused)" if self.paused else ""
        plan_times = self.loop.plan_times[-30:]
        plan_ms = 1e3 * float(np.median(plan_times)) if plan_times else 0.0
        iterations = self.loop.steps["iterations"][-30:]
        per_step = float(np.mean(iterations)) if iterations else 0.0
        lines = [
            f"{self._run_name()}, {self.loop.planner.config.name}: t = {self.loop.plant.time:.1f} s{paused}",
            "",
            f"planner {self.iterations_per_second():.0f} it/s ({per_step:.1f} per step), plan {plan_ms:.0f} ms, "
            f"real-time factor {self.real_time_factor():.2f}",
            "",
            "| cost term | value |",
            "|---|---|",
            *rows,
            f"| **total** | {total:.4g} |",
            "",
            *(f"- {name}: {value:.4g}" for name, value in metrics.items() if isinstance(value, int | float)),
        ]
        if self.recording is not None:
            lines.append(f"\nvideo: {self.recording.status}")
        if self.error is not None:
            lines.append(f"\n**stopped: {one_line(self.error)}**")
        return "\n".join(lines)

    # --- the end ----------------------------------------------------------------------------

    def wait(self, timeout: float | None = None) -> bool:
        """Until the loop ends (an error, or close()); True if it ended."""
        return self._stopped.wait(timeout)

    def close(self) -> None:
        self._stop = True
        self._running.set()
        for thread in self._threads:
            if thread.is_alive():
                thread.join()
        if self.recording is not None and not self.recording.done:
            self.recording.cancel()
        self.loop.close()
        self.server.stop()
