"""experiments/bound_study.py: the certificate study runs end to end on a small scripted dataset."""

import importlib.util
import json
import math
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _study():
    spec = importlib.util.spec_from_file_location("bound_study", REPO / "experiments" / "bound_study.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _in_unit(x) -> bool:
    return x is not None and math.isfinite(x) and 0.0 <= x <= 1.0


def _check(out: Path, factors) -> dict:
    for name in ("bound_study.json", "bound_study.md", "bound_study.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    res = json.loads((out / "bound_study.json").read_text())
    assert res["partial"] is False and res["quick"] is True
    assert {r["factor"] for r in res["settings"]} == set(factors)
    assert len(res["settings"]) == 2 * len(factors)  # two values per factor
    for r in res["settings"]:
        assert set(r["adapt"]) == {"td3bc", "bound"}
        for obj, a in r["adapt"].items():
            assert "failed" not in a, (obj, a.get("failed"))
            p, t = a["per_task"], a["transfer"]
            assert all(_in_unit(p[k]) for k in ("mean", "max", "heldout_mean", "heldout_max")), (obj, p)
            assert p["mean"] <= p["max"] and p["kl_mean"] >= 0 and p["m_eff_mean"] > 0
            # a window below the 20-step trajectories' span is an assumption Markov trajectories break
            assert p["valid"] is (r["k"] >= 19) and p["heldout_below_bound"] is True
            assert _in_unit(t["value"]) and _in_unit(t["floor"]) and t["floor"] <= t["value"]
            assert t["per_task_mean"] <= t["value"] + 1e-12 and t["valid"] is (r["k"] >= 19)
            assert len(a["tasks"]) == len(r["meta_test_tasks"])
            for task in a["tasks"]:  # the held-out loss lies below every task's bound
                assert _in_unit(task["value"]) and _in_unit(task["heldout"]), task
                assert task["heldout"] <= task["value"], (r["factor"], r["value"], obj, task)
            assert math.isfinite(a["meta_test_return"]) and a["episodes_per_task"] >= 1
        # Theorem 1, the paper's form and the tightened one
        assert math.isfinite(r["paper"]["value"]) and math.isfinite(r["tightened"]["value"])
        assert {"empirical", "task_complexity", "sample_complexity", "confidence"} <= set(r["paper"])
        assert r["paper"]["x_star_s"] == (1.0 if r["k"] == 0 else 20.0)
        assert isinstance(r["paper"]["vacuous"], bool) and r["paper"]["valid_as_stated"] is False
    best = res["smallest"]
    assert best["every_heldout_below_bound"] is True and not best["heldout_violations"]
    for obj in ("td3bc", "bound"):
        assert _in_unit(best[obj]["per_task_max"]["value"]) and _in_unit(best[obj]["transfer"]["value"])
    md = (out / "bound_study.md").read_text()
    assert "Theorem 1 (paper)" in md and "transfer" in md and "bound" in md
    return res


def test_quick_study_one_run_two_windows(tmp_path, scripted_data_path, capsys):
    """One trained run (the window factor only), certified at k = 0 and 19 after both adaptations."""
    out = tmp_path / "study"
    assert (
        _study().main(
            ["--data", str(scripted_data_path), "--out", str(out), "--quick", "--steps", "50", "--factors", "k"]
        )
        == 0
    )
    res = _check(out, ["k"])
    by_k = {r["k"]: r for r in res["settings"]}
    # the window changes only the certificates: the same run, adaptation and return
    assert by_k[0]["run"] == by_k[19]["run"]
    assert by_k[0]["adapt"]["td3bc"]["meta_test_return"] == by_k[19]["adapt"]["td3bc"]["meta_test_return"]
    assert by_k[0]["adapt"]["td3bc"]["per_task"]["m_eff_mean"] > by_k[19]["adapt"]["td3bc"]["per_task"]["m_eff_mean"]
    printed = capsys.readouterr().out
    assert "smallest per-task max" in printed and "every held-out loss below its per-task bound: yes" in printed


@pytest.mark.slow
def test_quick_study_every_factor_and_reuse(tmp_path, scripted_data, capsys):
    """``--quick`` in full (4 trained runs) on a dataset built in memory; a second call reuses the runs."""
    study = _study()
    out = tmp_path / "study"
    argv = ["--out", str(out), "--quick", "--steps", "50"]
    assert study.main(argv, dataset=scripted_data) == 0
    first = _check(out, ["n", "m", "k", "hidden"])
    assert len({r["run"] for r in first["settings"]}) == 4 and not any(r["reused"] for r in first["settings"])
    assert study.main(argv, dataset=scripted_data) == 0
    again = _check(out, ["n", "m", "k", "hidden"])
    assert all(r["reused"] for r in again["settings"])
    for a, b in zip(first["settings"], again["settings"], strict=True):
        for obj in ("td3bc", "bound"):
            assert a["adapt"][obj]["per_task"]["mean"] == pytest.approx(b["adapt"][obj]["per_task"]["mean"])
            assert a["adapt"][obj]["meta_test_return"] == pytest.approx(b["adapt"][obj]["meta_test_return"])
