"""The package as installed: one version source, its metadata, py.typed, LICENSE and
CITATION.cff, the optional extra `solvers` (CVXPY, ECOS, QOCO) and what the optimizer imports."""

from __future__ import annotations

import importlib.metadata
import importlib.resources
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import trajdiffuser
from trajdiffuser.errors import UserError

ROOT = Path(__file__).resolve().parents[1]


def _pyproject() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)


def test_one_version_source():
    project = _pyproject()
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "trajdiffuser.__version__"}
    assert trajdiffuser.__version__ == importlib.metadata.version("trajdiffuser")


def test_license_metadata_and_files():
    project = _pyproject()
    assert project["project"]["license"] == "MIT" and project["project"]["license-files"] == ["LICENSE"]
    assert any(r.replace(" ", "").startswith("setuptools>=") for r in project["build-system"]["requires"])
    assert importlib.metadata.metadata("trajdiffuser")["License-Expression"] == "MIT"
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "TrajDiffuser developers" in text
    assert (ROOT / "CITATION.cff").is_file()


def test_citation_cff_parses():
    yaml = pytest.importorskip("yaml")
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software" and cff["license"] == "MIT"
    paper = cff["preferred-citation"]
    assert paper["title"].startswith("Compositional Diffusion Models for Powered Descent")
    assert [a["family-names"] for a in paper["authors"]] == ["Briden", "Du", "Zucchelli", "Linares"]
    assert "version" not in cff  # the version lives in trajdiffuser/__init__.py only


def test_py_typed_ships():
    assert importlib.resources.files("trajdiffuser").joinpath("py.typed").is_file()
    assert "py.typed" in _pyproject()["tool"]["setuptools"]["package-data"]["trajdiffuser"]


def test_cvxpy_solvers_are_an_extra():
    project = _pyproject()["project"]
    core = " ".join(project["dependencies"])
    for name in ("cvxpy", "ecos", "qoco"):
        assert name not in core
        assert any(r.startswith(name) for r in project["optional-dependencies"]["solvers"])


def test_optimizer_import_loads_no_optional_module():
    code = ("import json, sys, trajdiffuser.optimizer; "
            "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    loaded = set(json.loads(out.stdout.strip().splitlines()[-1]))
    assert not loaded & {"cvxpy", "ecos", "qoco", "sklearn", "matplotlib"}


@pytest.fixture
def fresh_subproblems():
    from trajdiffuser.optimizer import scvx

    scvx.get_subproblem.cache_clear()
    scvx._cvxpy_subproblem.cache_clear()
    yield scvx
    scvx.get_subproblem.cache_clear()
    scvx._cvxpy_subproblem.cache_clear()


@pytest.mark.parametrize("solver", ["clarabel-cvxpy", "ecos", "qoco"])
def test_missing_cvxpy_names_the_extra(monkeypatch, fresh_subproblems, solver):
    from trajdiffuser.optimizer.socp import Structure

    monkeypatch.setitem(sys.modules, "cvxpy", None)  # `import cvxpy` now raises ImportError
    monkeypatch.delitem(sys.modules, "trajdiffuser.optimizer.subproblem", raising=False)
    with pytest.raises(UserError) as err:
        fresh_subproblems.get_subproblem(Structure(20, False), solver)
    message = str(err.value)
    assert "\n" not in message and "cvxpy" in message and "pip install 'trajdiffuser[solvers]'" in message
    # the default solver does not need it
    assert fresh_subproblems.get_subproblem(Structure(20, False), "clarabel") is not None


def test_missing_ecos_through_solve(monkeypatch, fresh_subproblems):
    pytest.importorskip("cvxpy")
    from trajdiffuser import sample_problem
    from trajdiffuser.optimizer import Settings, solve

    monkeypatch.setitem(sys.modules, "ecos", None)
    with pytest.raises(UserError, match=r"solver 'ecos' needs ecos .*trajdiffuser\[solvers\]"):
        solve(sample_problem(0, 0), settings=Settings(solver="ecos"))
