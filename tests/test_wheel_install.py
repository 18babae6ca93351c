"""The package as a user gets it: build a wheel, install it into a fresh virtual environment
outside the repository, and run a trace preset there (issue 16: ``srpt run --delay urban5g``
used to fail after ``pip install`` because the traces lived only in the development tree).

Bounded and offline-ish: the wheel is built from a copy of the sources (pip's build isolation
takes setuptools and wheel from its cache or the configured index), installed with
``--no-deps``, and the fresh environment borrows the test interpreter's installed
dependencies through a ``.pth`` path entry placed *after* its own site-packages (path entries
added by a ``.pth`` file do not run that folder's own ``.pth`` hooks, so the editable install
of the repository stays invisible). What is tested is the wheel's content: the package data
(the CICV5G traces and their README, the track files) and that the code finds it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "netem", "operator_side", "tools", "vehicle_side")

pytestmark = pytest.mark.slow


def _run(cmd, **kw):
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kw)
    assert p.returncode == 0, f"{cmd}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p


@pytest.fixture(scope="module")
def fresh_env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build", "dist")
    for pkg in PACKAGES:
        shutil.copytree(REPO / pkg, src / pkg, ignore=ignore)
    for f in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / f, src / f)
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp / "dist"),
          str(src)])
    (wheel,) = (tmp / "dist").glob("srpt_teleop-*.whl")
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    py = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q",
          str(wheel)])
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"]
                     ).stdout.strip())
    (site / "zz_borrowed_dependencies.pth").write_text(sysconfig.get_path("purelib") + "\n")
    work = tmp / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["SRPT_SHARED_DATA"] = str(tmp / "no-shared-data-here")  # the package needs none
    return venv, site, work, env


def test_wheel_ships_the_traces_and_finds_them(fresh_env):
    venv, site, work, env = fresh_env
    for name in ("urban_n78_v20_run01.csv", "w2s_n78_v30_run01.csv", "rural_n8_v10_run01.csv",
                 "README.md"):
        assert (site / "netem" / "data" / "cicv5g" / name).is_file(), name
    readme = (site / "netem" / "data" / "cicv5g" / "README.md").read_text()
    assert "CC BY 4.0" in readme and "10.5281/zenodo.17475688" in readme
    code = ("import json, netem, common.track as t; from netem.presets import link_pair_config;"
            "print(json.dumps([netem.__file__, t.__file__] + [link_pair_config(n)[0].delay.path"
            " for n in ('urban5g', 'w2s5g', 'rural5g')]))")
    paths = json.loads(_run([str(venv / "bin" / "python"), "-c", code], cwd=work,
                            env=env).stdout)
    for p in paths:
        assert Path(p).resolve().is_relative_to(site.resolve()), p


def test_trace_preset_runs_from_the_installed_wheel(fresh_env):
    venv, site, work, env = fresh_env
    p = _run([str(venv / "bin" / "srpt"), "run", "--delay", "urban5g", "--transport",
              "inprocess", "--set", "vehicle.s_end_m=25", "--out-dir", str(work / "runs"),
              "--json"], cwd=work, env=env)
    summary = json.loads(p.stdout)
    assert summary["completed"] and summary["delay"] == "urban5g"
    assert summary["messages"]["delivered"] > 100
    assert Path(summary["run_dir"]).is_relative_to(work)
