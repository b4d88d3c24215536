"""dexmpc gui: the page served on loopback, weights reaching the planner, saved weights loading,
bad input refused (viser, real closed loop in real time)."""

from __future__ import annotations

import math
import socket
import time
import urllib.request

import pytest

pytest.importorskip("viser")

from dexmpc.cli.main import main
from dexmpc.cost.weights import ConfigError, load_cost_config
from dexmpc.gui.app import GuiSession
from dexmpc.gui.controls import weight_value
from dexmpc.runtime.episode import prepare
from dexmpc.runtime.spec import RunSpec
from dexmpc.tasks.registry import get_task_class


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def session():
    gui = GuiSession(RunSpec("rolling", seed=0, realtime=True, nthread=1), port=_free_port()).start()
    yield gui
    gui.close()


def _wait_for(condition, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.05)
    return False


def test_the_page_is_served_on_loopback(session):
    with urllib.request.urlopen(session.url, timeout=10) as reply:
        page = reply.read().decode()
    assert session.url.startswith("http://127.0.0.1:") and "<html" in page and "viser" in page.lower()


def test_the_loop_runs_and_the_view_follows(session):
    assert _wait_for(lambda: len(session.loop.log.times) > 10 and session.view_updates > 10)


def test_a_typed_weight_reaches_the_planners_objective(session):
    session.weight_handles["orientation"]["number"].value = 50.0
    assert session.task.objective.cost.weights.orientation == 50.0


def test_a_log_slider_sets_the_weight_of_its_position(session):
    session.weight_handles["hold_ball"]["slider"].value = 1.0  # log10: 10
    assert session.task.objective.cost.weights.hold_ball == pytest.approx(10.0)


def test_a_vector_component_changes_alone(session):
    before = session.task.objective.cost.weights.in_hand
    session.weight_handles["in_hand_z"]["number"].value = 500.0
    assert session.task.objective.cost.weights.in_hand == (before[0], before[1], 500.0)


def test_a_weight_out_of_bounds_is_refused(session):
    before = session.task.objective.cost.weights.orientation
    session.weight_handles["orientation"]["number"].value = 1e9
    assert session.task.objective.cost.weights.orientation == before and session.message.startswith("refused")


def test_the_refused_value_is_put_back_in_the_field(session):
    session.weight_handles["orientation"]["number"].value = -5.0
    assert session.weight_handles["orientation"]["number"].value == session.task.cost.weights.orientation


def test_sigma_reaches_the_planner(session):
    session.planner_handles["sigma"]["number"].value = 0.2
    assert _wait_for(lambda: session.loop.planner.config.sigma == 0.2)


def test_a_planner_parameter_reaches_the_planner(session):
    session.planner_handles["num_samples"]["number"].value = 12
    assert _wait_for(lambda: session.loop.planner.config.num_samples == 12)


def test_a_planner_value_the_config_refuses_is_put_back(session):
    session.planner_handles["horizon"]["number"].value = 5000
    assert session.planner_handles["horizon"]["number"].value == session.planner_settings.horizon


def test_the_plots_show_the_cost_terms_over_time_and_over_the_horizon(session):
    assert _wait_for(lambda: len(session.plots.cost.data[0]) > 10 and len(session.plots.horizon.data[0]) > 0)
    assert len(session.plots.horizon.data[0]) == session.loop.planner.config.horizon


def test_a_step_while_paused_advances_one_control_period(session):
    session.toggle_pause()
    try:
        assert _wait_for(lambda: session.holding)  # the step under way when it paused is done
        held = len(session.loop.log.times)
        session.step()
        assert _wait_for(lambda: len(session.loop.log.times) > held and session.holding)
        assert len(session.loop.log.times) == held + 1
    finally:
        session.toggle_pause()


def test_saved_planner_settings_load_with_the_weights(session, tmp_path):
    session.planner_handles["num_samples"]["number"].value = 14
    path = session.save_weights(tmp_path / "w.toml")
    assert prepare(RunSpec("rolling", weights_path=path, realtime=True)).planner.num_samples == 14


def test_saved_weights_load_with_the_new_value(session, tmp_path):
    session.weight_handles["orientation"]["number"].value = 75.0
    path = session.save_weights(tmp_path / "w.toml")
    default = get_task_class("rolling").defaults_for()[0]
    assert load_cost_config(path, default).weights.orientation == 75.0


def test_saved_weights_match_the_planners_whole_set(session, tmp_path):
    path = session.save_weights(tmp_path / "w.toml")
    default = get_task_class("rolling").defaults_for()[0]
    assert load_cost_config(path, default).weights == session.task.cost.weights


def test_pause_holds_the_plant_until_resumed(session):
    session.toggle_pause()
    try:
        assert _wait_for(lambda: session.holding)  # the step under way when it paused is done
        held = session.loop.plant.time
        time.sleep(0.3)
        assert session.loop.plant.time == held
    finally:
        session.toggle_pause()


def test_reset_starts_the_episode_over(session):
    assert _wait_for(lambda: session.loop.plant.time > 1.0)
    session.request_reset()
    assert _wait_for(lambda: session.loop.plant.time < 0.5)


@pytest.fixture
def fresh():
    gui = GuiSession(RunSpec("rolling", seed=0, realtime=True, nthread=1), port=_free_port()).start()
    yield gui
    gui.close()


def test_another_planner_brings_its_own_parameters(fresh):
    fresh.select_planner("mppi")
    assert _wait_for(lambda: fresh.loop.planner.config.name == "mppi" and "temperature" in fresh.planner_handles)


def test_another_task_brings_its_own_weight_controls(fresh):
    fresh.select_task("catching")
    assert _wait_for(lambda: fresh.message == "loaded catching")
    catching = get_task_class("catching").defaults_for()[0]
    shown = {name: handles["number"].value for name, handles in fresh.weight_handles.items()}
    assert shown == {c.name: weight_value(catching, c) for c in fresh.weights}


def test_catching_gets_a_throw_button(fresh):
    fresh.select_task("catching")
    assert _wait_for(lambda: fresh.message == "loaded catching")
    assert [b.label for b in fresh._run_handles if hasattr(b, "on_click")] == ["Throw"]


def test_the_axis_option_switches_the_rolling_axis(fresh):
    fresh.select_task_option("axis", "+x")
    assert _wait_for(lambda: getattr(fresh.task, "axis_name", None) == "+x")


def test_a_throw_on_a_task_without_throws_is_refused_and_the_loop_runs_on(fresh):
    fresh.request_scenario_action("throw")
    assert _wait_for(lambda: fresh.message.startswith("refused: rolling has no scenario action"))
    t = fresh.loop.plant.time
    assert _wait_for(lambda: fresh.loop.plant.time > t + 0.1)


def test_a_port_in_use_is_one_line_and_exit_2(capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        status = main(["gui", "rolling", "--port", str(port)])
    err = capsys.readouterr().err
    assert status == 2 and err.startswith("dexmpc: error: --port") and err.count("\n") == 1


def test_a_host_that_cannot_be_bound_is_refused():
    with pytest.raises(ConfigError, match="cannot serve on"):
        GuiSession(RunSpec("rolling", realtime=True), host="192.0.2.1", port=_free_port())


def test_log_controls_span_their_bounds():
    from dexmpc.gui.controls import weight_controls

    controls = weight_controls("rolling", get_task_class("rolling").defaults_for()[0])
    orientation = next(c for c in controls if c.name == "orientation")
    assert orientation.log and orientation.slider_range == (0.0, math.log10(2000.0))


def test_a_task_gets_sliders_for_the_terms_it_offers_and_those_it_weighs():
    from dexmpc.gui.controls import weight_controls

    rolling = get_task_class("rolling").defaults_for()[0]
    names = {c.term for c in weight_controls("rolling", rolling)}
    assert "landing" not in names and "panda_actuator" not in names
    weighed = rolling.model_copy(update={"weights": rolling.weights.model_copy(update={"landing": 5.0})})
    assert "landing" in {c.term for c in weight_controls("rolling", weighed)}


def test_every_weight_typed_by_a_websocket_client_reaches_the_planner():
    from dexmpc.gui.bench import bench_gui

    result = bench_gui("rolling", seconds=1.5, nthread=1, options={"axis": "-y"})
    assert result["weight_changes_sent"] >= 2 and result["weight_changes_used"] == result["weight_changes_sent"]


def test_bench_gui_refuses_a_json_path_in_a_missing_folder(tmp_path, capsys):
    status = main(["bench", "gui", "--json", str(tmp_path / "missing" / "out.json")])
    assert status == 2 and capsys.readouterr().err.startswith("dexmpc: error: ")


def test_record_writes_an_mp4_of_the_next_seconds(session, tmp_path):
    recording = session.record(0.2, tmp_path / "clip.mp4")
    assert _wait_for(lambda: recording.done, timeout=60.0) and recording.status == f"saved {tmp_path / 'clip.mp4'}"


def test_a_recording_to_a_missing_folder_is_refused(session, tmp_path):
    with pytest.raises(ConfigError):
        session.record(1.0, tmp_path / "missing" / "clip.mp4")


def test_the_planner_controls_are_the_planners_numeric_parameters():
    from dexmpc.gui.controls import planner_controls
    from dexmpc.planners.registry import planner_config

    names = [c.name for c in planner_controls(planner_config({"name": "cem"}))]
    assert names == ["order", "num_knots", "num_samples", "horizon", "sigma", "noise_correlation", "num_elites",
                     "std_min", "smoothing"]  # fmt: skip


def test_an_integer_control_refuses_a_fraction():
    from dexmpc.gui.controls import Control

    with pytest.raises(ConfigError, match=r"num_samples: 2\.5 is not a whole number"):
        Control("num_samples", 1, 4096, True, integer=True).check(2.5)
