"""The loop benchmark's parts measure what they say (timings are reported, never asserted)."""

import pytest

from clients.bench.loop import bare_ring, in_process_rate, median_pair, node_work, ring_grasps, service_scaling
from models.box import BoxSpec
from models.grasp import grasp_matrix
from service.cooperation.task import Phases, RectanglePath, TaskConfig


def test_generated_grasps_ring_the_box_and_push_inward():
    box = BoxSpec()
    for n in (2, 3, 8):
        frames = ring_grasps(n, box)
        points = [f[:3, 3] for f in frames]
        for f, p in zip(frames, points):
            assert f[:3, :3].T @ f[:3, :3] == pytest.approx(__import__("numpy").eye(3))
            assert f[:3, 2] @ p == pytest.approx(-box.half), "z points at the centre"
        assert grasp_matrix(__import__("numpy").array(points), __import__("numpy").zeros(3)).shape == (6, 6 * n)


def test_service_scaling_runs_every_arm_count_on_the_real_cycle():
    report = service_scaling(arms=(2, 4), cycles=300)
    assert [r["arms"] for r in report] == [2, 4]
    for r in report:
        assert 0.0 < r["median_us"] <= r["p99_us"]
        assert r["qp_fast_path_share"] > 0.0


def test_node_work_runs_the_whole_task_through_the_nodes_messages():
    task = TaskConfig(name="tiny", path=RectanglePath(width=0.01, height=0.01),
                      phases=Phases(hold=0.02, squeeze=0.05, settle=0.02, final_hold=0.02))
    report = node_work(task)
    # as many cycles as the in-process loop (within the one whose setpoints the finished task withholds)
    assert abs(report["cycles"] - in_process_rate(task)["cycles"]) <= 1
    assert set(report["median_us_per_cycle"]) == {"plant", "robot/sv3x", "robot/up6", "service"}
    assert all(t > 0.0 for t in report["median_us_per_cycle"].values())


@pytest.mark.multiprocess
@pytest.mark.parametrize("lag", [0, 1])
def test_bare_ring_completes_its_cycles(lag):
    report = bare_ring(cycles=300, lag=lag)
    assert report["cycles"] == 300 and report["cycles_per_s"] > 0.0


def test_the_median_pair_is_the_middle_ratio_and_the_higher_of_two():
    runs = [{"ring_over_cell": r, "k": k} for k, r in enumerate([2.3, 1.9, 2.1])]
    assert median_pair(runs)["k"] == 2
    assert median_pair(runs[:2])["ring_over_cell"] == 2.3  # an even count: not the kinder of the middle two
    assert median_pair(runs[1:2])["k"] == 1
    with pytest.raises(ValueError, match="at least one"):
        median_pair([])
