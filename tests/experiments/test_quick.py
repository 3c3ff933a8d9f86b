"""``rtfa reproduce all --quick`` through the real console script: the paper's qualitative results.

One module-scoped run of all six experiments (2 worker processes) feeds the per-experiment
assertions; a second run of one experiment in-process checks that the same seed gives the same
numbers bit for bit, and the Dask test does the same on a real
``distributed.LocalCluster``.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import registry
from experiments.executor import DaskExecutor, LocalExecutor
from experiments.runner import reproduce

CONTEXT_KEYS = {"started", "wall_seconds", "task_seconds", "executor", "command"}
"""summary.json keys that describe the run (time, executor), not its numbers."""


def assert_same_numbers(found, expected, path="summary"):
    """Equal structure, keys and values, floats bit for bit (the bench is bit-reproducible in any process)."""
    if isinstance(expected, dict):
        assert isinstance(found, dict) and set(found) == set(expected), path
        for key in expected:
            if path != "summary" or key not in CONTEXT_KEYS:
                assert_same_numbers(found[key], expected[key], f"{path}.{key}")
    elif isinstance(expected, list):
        assert isinstance(found, list) and len(found) == len(expected), path
        for i, (a, b) in enumerate(zip(found, expected)):
            assert_same_numbers(a, b, f"{path}[{i}]")
    else:
        assert found == expected, path


def summaries_of(out: Path, name: str) -> dict:
    return json.loads((out / name / "summary.json").read_text())


@pytest.fixture(scope="module")
def quick_all(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "out"
    rtfa = Path(sys.executable).with_name("rtfa")
    command = [str(rtfa), "reproduce", "all", "--quick", "--out", str(out), "--jobs", "2", "--seed", "3"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    assert done.returncode == 0, done.stderr[-3000:]
    return out, done, {name: summaries_of(out, name) for name in registry.names()}


def test_all_writes_every_summary_figure_and_report_section(quick_all):
    out, done, found = quick_all
    assert "100%" in done.stderr  # the progress bar reached the end
    report = (out / "report.md").read_text()
    assert "seed 3, quick parameters, executor: 2 local worker processes" in report
    for name, summary in found.items():
        assert summary["experiment"] == name and summary["quick"] is True and summary["seed"] == 3
        section = (out / name / "report.md").read_text()
        assert section.startswith(f"# {name}: ") and "| quantity | ours | paper | note |" in section
        assert f"## {name}: " in report
        pngs = sorted(p.name for p in (out / name).glob("*.png"))
        assert pngs, name
        for png in pngs:
            assert (out / name / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert f"![{png}]({name}/{png})" in report
        assert f"{name}: {out}/{name}/summary.json" in done.stdout


def test_summary_keys_are_those_the_issue_names(quick_all):
    _, _, found = quick_all
    required = {
        "control": {"coefficients_true", "coefficients_estimated", "coefficient_rel_error", "planet_flux_ratio"},
        "bart": {"variance_initial", "variance_final", "variance_reduction", "pv_reduction"},
        "rtfa": {"variance_reduction"},
        "imperfect-wfs": {"convergence_exposures_ideal", "convergence_exposures_imperfect", "slowdown",
                          "scale_factor", "ratio_correlation"},
    }
    for name, keys in required.items():
        assert keys <= set(found[name]), (name, keys - set(found[name]))
    assert set(found["rtfa"]["variance_reduction"]) == {"none", "1e-3", "1e-2.5"}
    assert {"sweeps", "convergence_rule"} <= set(found["convergence"])
    assert set(found["convergence"]["sweeps"]) == {"search_functions", "strehl", "scale"}


def test_control_recovers_the_planet_within_two_percent_and_the_coefficients(quick_all):
    control = quick_all[2]["control"]
    # The reported variant: the paper's model at the paper's NCPA, relinearised on the same frames.
    assert control["reported_variant"] == "relinearized" and "truncation error" in control["reported_variant_why"]
    assert control["variants"]["relinearized"]["scale"] == 1.0 and control["variants"]["relinearized"]["form"] == "complex"
    assert control["planet_flux_ratio"] == pytest.approx(1.0, abs=0.02)
    assert control["planet_flux_ratio"] == pytest.approx(0.99964, rel=0.01)
    assert control["reproduces_paper_within_1pct"] is True
    for method, ratio in control["variants"]["relinearized"]["planet_flux_ratio_by_method"].items():
        assert ratio == pytest.approx(1.0, abs=0.02), method
    assert control["variants"]["weak-ncpa"]["planet_flux_ratio"] == pytest.approx(1.0, abs=0.02)
    true, estimated = np.array(control["coefficients_true"]), np.array(control["coefficients_estimated"])
    assert np.all(true != 0) and len(true) == 4  # Z43-Z46, each present
    np.testing.assert_allclose(estimated, true, rtol=1e-3)
    np.testing.assert_allclose(control["coefficient_rel_error"], (estimated - true) / true, rtol=1e-12)
    # The paper's first-order model at the full NCPA: coefficients within a few %, the planet flux not.
    paper = control["variants"]["paper"]
    assert np.max(np.abs(paper["coefficient_rel_error"])) < 0.05
    assert abs(paper["planet_flux_ratio"] - 1) > 0.5


def test_control_reads_the_one_pass_variant_off_the_relinearized_run():
    from experiments import control

    for name, run in control.FIRST_PASS_OF.items():
        assert control.VARIANTS[run]["relinearize"] > 0
        assert control.VARIANTS[name] == {**control.VARIANTS[run], "relinearize": 0}, name
    tasks = control.plan(control.QUICK, seed=3)
    assert [t.label for t in tasks] == [f"control-{n}" for n in control.VARIANTS if n not in control.FIRST_PASS_OF]


def test_more_search_functions_converge_more_slowly(quick_all):
    sweep = {c["search_functions"]: c for c in quick_all[2]["convergence"]["sweeps"]["search_functions"]}
    few, many = sweep[4]["methods"]["AL"], sweep[13]["methods"]["AL"]
    assert few["converged_at"] is not None and many["converged_at"] is not None
    assert many["converged_at"] > few["converged_at"]
    assert many["removed_99_at"] > few["removed_99_at"]
    # and more slowly in the curve itself: after 50 exposures the 13-mode estimate is far worse
    assert many["variance"][1] > 10 * few["variance"][1]


def test_al_removes_the_ncpa_fast_at_high_strehl(quick_all):
    """Paper Fig. 2: at high Strehl AL converges fast. (Its other claim, PL unreliable there, is
    not asserted: the quick runs' PL floor at S = 0.95 is below AL's; see docs/reproduction.md.)"""
    runs = {c["label"]: c for c in quick_all[2]["convergence"]["sweeps"]["strehl"]}
    high = runs["S=0.95"]
    assert high["mean_strehl"] == pytest.approx(0.95, abs=0.02)
    assert high["methods"]["AL"]["removed_99_at"] <= 50
    assert high["methods"]["AL"]["converged_at"] is not None


def test_ncpa_scale_100_breaks_the_small_aberration_model(quick_all):
    scales = {c["label"]: c for c in quick_all[2]["convergence"]["sweeps"]["scale"]}
    small, large = scales["scale 1"], scales["scale 100"]
    assert small["methods"]["AL"]["converged_at"] is not None
    assert small["methods"]["AL"]["floor"] < 1e-3 * small["variance_ncpa"]
    assert large["methods"]["AL"]["converged_at"] is None  # floor ~ the NCPA's own variance
    assert large["methods"]["AL"]["floor"] > 0.5 * large["variance_ncpa"]


def test_bart_reduces_the_variance_over_100_times_and_the_peak_to_valley(quick_all):
    bart = quick_all[2]["bart"]
    assert bart["variance_reduction"] >= 100
    assert bart["variance_reduction"] == pytest.approx(bart["variance_initial"] / bart["variance_final"])
    assert 0.9 <= bart["pv_reduction"] < 1
    assert bart["updates"] == 4 and bart["mean_strehl"] == pytest.approx(0.95, abs=0.02)


def test_rtfa_reduces_the_variance_most_without_a_planet(quick_all):
    reduction = quick_all[2]["rtfa"]["variance_reduction"]
    assert reduction["none"] > 1e5
    assert reduction["none"] > reduction["1e-3"] > reduction["1e-2.5"] > 10


def test_imperfect_wfs_scale_factor_off_while_ratios_stay_right(quick_all):
    wfs = quick_all[2]["imperfect-wfs"]
    assert abs(wfs["scale_factor"] - 1) > 0.2
    assert wfs["ratio_correlation"] > 0.9
    ideal = wfs["convergence_exposures_ideal"]
    assert ideal is not None and ideal <= 2 * 150  # two updates of T_c = 150
    slower = wfs["convergence_exposures_imperfect"]
    assert slower is None or slower >= ideal  # (seed-dependent: its floor sits near the 99% threshold)
    assert wfs["floor"]["imperfect"] > 100 * wfs["floor"]["ideal"]


def test_noise_runs_report_weighting_and_the_al_comparison(quick_all):
    runs = quick_all[2]["noise"]["runs"]
    assert set(runs) == {"I=5", "I=5, weighted", "I=5, AL"}
    assert runs["I=5, weighted"]["weighting"] is True and runs["I=5"]["weighting"] is False
    # 1e10 photons/ms/m^2 is I = -7.9: I = 5 is 10^(0.4 * 12.9) ~ 1.5e5 times fainter
    assert runs["I=5"]["star_photons_per_frame"] == pytest.approx(3.41e6, rel=0.01)
    for label in ("I=5", "I=5, weighted"):
        assert runs[label]["method"] == "joint" and runs[label]["variance_reduction"]["1000"] > 100
    assert runs["I=5, AL"]["variance_reduction"]["470"] < 1  # AL diverges with photon noise


def test_same_seed_gives_the_same_numbers_in_process_another_seed_does_not(quick_all, tmp_path):
    found = quick_all[2]["control"]
    reproduce(["control"], tmp_path, quick=True, seed=3, executor=LocalExecutor(1))
    assert_same_numbers(summaries_of(tmp_path, "control"), found)
    reproduce(["control"], tmp_path / "other", quick=True, seed=4, executor=LocalExecutor(1))
    other = summaries_of(tmp_path / "other", "control")
    assert other["planet_flux_ratio"] != pytest.approx(found["planet_flux_ratio"], rel=1e-3)


def test_dask_local_cluster_gives_the_local_numbers(quick_all, tmp_path):
    distributed = pytest.importorskip("distributed")
    _, _, found = quick_all
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  scheduler_port=0) as cluster:
        address = cluster.scheduler_address
        executor = DaskExecutor(address.removeprefix("tcp://"))
        assert executor.describe() == f"Dask cluster at {address}"
        result = reproduce(["control"], tmp_path, quick=True, seed=3, executor=executor)
    assert result["control"]["executor"] == f"Dask cluster at {address}"
    assert_same_numbers(summaries_of(tmp_path, "control"), found["control"])
