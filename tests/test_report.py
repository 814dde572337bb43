"""`trajdiffuser report --budget small` with the shipped model: every section, one HTML page."""

from __future__ import annotations

import json

from trajdiffuser.cli import main


def test_small_report_regenerates_everything(tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["report", "--out", str(out), "--budget", "small"]) == 0
    results = json.loads((out / "report.json").read_text())
    assert set(results) >= {"solve", "warmstart", "samples", "optimality", "runtime", "machine", "model"}
    assert results["warmstart"]["warm"]["converged_rate"] is not None
    assert results["warmstart"]["ratios"]["wall_paired_median"] > 0
    assert results["model"]["dataset"]["root_seed"] == 1  # the shipped model; held-out seed is 2
    html = (out / "report.html").read_text()
    for heading in ("Does the warm start pay?", "Sample quality", "Degree of optimality", "Runtime"):
        assert heading in html
    assert "paper" in html and "data:image/png;base64," in html  # self-contained, with the paper's numbers
    for png in ("runtime.png", "samples/dynamics_violation.png", "samples/comparison.png"):
        assert (out / png).stat().st_size > 0
