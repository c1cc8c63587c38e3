"""Every module of the installed package imports from a plain install (the `dev` extra, no optional
environment), and the folders at the top (`tasks/`, `planning/`, `learners/`) import only as
`topovla_ms.*` (setuptools package-dir). Checked in a fresh interpreter outside the checkout, so neither the
repository root on `sys.path` nor an import made by another test can hide a missing module."""

from __future__ import annotations

import json
import subprocess
import sys

_CHECK = r"""
import importlib, importlib.util, json, pkgutil
mods, bad = [], []
for pkg in ("topovla_ms", "topovla_ms.tasks", "topovla_ms.planning", "topovla_ms.learners"):
    p = importlib.import_module(pkg)
    mods += [pkg] + [m.name for m in pkgutil.walk_packages(p.__path__, pkg + ".")]
mods = sorted(set(mods))
for m in mods:
    try:
        importlib.import_module(m)
    except Exception as e:
        bad.append(f"{m}: {type(e).__name__}: {e}")
generic = [g for g in ("tasks", "planning", "learners") if importlib.util.find_spec(g) is not None]
print(json.dumps({"modules": mods, "bad": bad, "generic": generic}))
"""


def test_every_module_imports_from_the_install_and_no_generic_name_is_installed(tmp_path):
    res = subprocess.run(
        [sys.executable, "-P", "-c", _CHECK], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["bad"] == [], "\n".join(out["bad"])
    assert out["generic"] == [], f"generic top-level modules installed: {out['generic']}"
    mods = set(out["modules"])
    assert {"topovla_ms.tasks.box_pickup", "topovla_ms.planning.rrt", "topovla_ms.learners.train"} <= mods
    assert len(mods) > 60
