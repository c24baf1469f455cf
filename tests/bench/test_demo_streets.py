"""bench.demo_streets' reading of a demo's summary and its means over streets."""

from __future__ import annotations

import pytest

from bench.demo_streets import figures, means, variants


def _summary(t_err: float, ate_after: float, median_after: float, within: float) -> dict[str, object]:
    return {
        "odometry_a": {"t_err_percent": t_err, "r_err_deg_per_m": 0.002, "ate_rmse_m": 0.3},
        "map_ate_m": {"before": 40.0, "after": ate_after},
        "reloc_median_m": {"before": 41.0, "after": median_after},
        "reloc_within_5m": {"before": 0.0, "after": within},
    }


def test_the_figures_are_the_ones_after_the_worker() -> None:
    f = figures(_summary(0.5, 0.35, 0.31, 1.0))
    assert f == {"A's t_err %": 0.5, "map ATE m": 0.35, "reloc median m": 0.31, "reloc within 5 m": 1.0}


def test_the_mean_is_over_streets_per_figure() -> None:
    rows = [figures(_summary(0.4, 0.30, 0.20, 1.0)), figures(_summary(0.8, 0.50, 0.60, 0.5))]
    m = means(rows)
    assert m["A's t_err %"] == pytest.approx(0.6)
    assert m["map ATE m"] == pytest.approx(0.40)
    assert m["reloc median m"] == pytest.approx(0.40)
    assert m["reloc within 5 m"] == pytest.approx(0.75)


def test_each_combination_of_the_switches_runs_with_its_environment() -> None:
    assert variants({"settle_road": "on", "reject_moving": "on"}) == [
        (
            "default",
            {
                "ATDN_VO_SETTLE_ROAD": "true",
                "ATDN_VO_REJECT_MOVING": "true",
                "ATDN_VO_WARP_REFINE": "true",
                "ATDN_MOUNT_ESTIMATE_PAIRS": "100",
                "ATDN_LOOP_EQUALIZE": "true",
            },
        )
    ]
    both = variants({"settle_road": "on", "reject_moving": "both"})
    assert [label for label, _ in both] == ["moving rejected on", "moving rejected off"]
    assert both[1][1] == {
        "ATDN_VO_SETTLE_ROAD": "true",
        "ATDN_VO_REJECT_MOVING": "false",
        "ATDN_VO_WARP_REFINE": "true",
        "ATDN_MOUNT_ESTIMATE_PAIRS": "100",
        "ATDN_LOOP_EQUALIZE": "true",
    }
    four = variants({"settle_road": "both", "reject_moving": "both"})
    assert len(four) == 4 and four[3][0] == "road settled off, moving rejected off"
    assert four[3][1]["ATDN_VO_SETTLE_ROAD"] == four[3][1]["ATDN_VO_REJECT_MOVING"] == "false"
    plain = variants({"settle_road": "on", "reject_moving": "on", "warp_refine": "both"})
    assert [label for label, _ in plain] == ["warp pass on", "warp pass off"]
    assert plain[1][1]["ATDN_VO_WARP_REFINE"] == "false"
    turn = variants({"mount_estimate": "both"})
    assert [label for label, _ in turn] == ["turn estimated on", "turn estimated off"]
    assert [env["ATDN_MOUNT_ESTIMATE_PAIRS"] for _, env in turn] == ["100", "0"]
    equalized = variants({"loop_equalize": "both"})
    assert [label for label, _ in equalized] == ["loop pairs equalized on", "loop pairs equalized off"]
    assert [env["ATDN_LOOP_EQUALIZE"] for _, env in equalized] == ["true", "false"]
