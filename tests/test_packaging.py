"""A regular (non-editable) install has the default hyperparameters: zoo_configs/ ships as package data."""

from __future__ import annotations

import importlib.util
import json
import shutil
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Run in the unpacked wheel alone: -I ignores PYTHONPATH and the user site, -S skips the .pth files (an
# editable install of the checkout among them); the dependencies come from this interpreter's
# site-packages, appended after the wheel.
PROBE = """
import json, sys
sys.path[:0] = [{wheel_dir!r}]
sys.path += {site_dirs!r}
import rcql_sb3
from rcql_sb3.experiment.config import default_conf_file, resolve_hyperparams
from rcql_sb3.datasets import DEFAULT_DATASET_ID
key, params = resolve_hyperparams("rcql", DEFAULT_DATASET_ID, "Hopper-v5")
print(json.dumps({{"package": rcql_sb3.__file__, "config": str(default_conf_file("rcql")), "key": key,
                  "n_timesteps": params["n_timesteps"], "bc": default_conf_file("bc").is_file()}}))
"""


@pytest.mark.skipif(
    importlib.util.find_spec("setuptools") is None, reason="setuptools (the build backend) is not installed"
)
def test_wheel_ships_the_default_configs(tmp_path):
    # build from a copy: a build must not leave build/ or *.egg-info in the checkout
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("rcql_sb3", "zoo_configs"):
        shutil.copytree(REPO / name, src / name, ignore=ignore, symlinks=True)  # as in a checkout
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-cache-dir",
         "--no-index", "-w", str(tmp_path / "dist"), str(src)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = (tmp_path / "dist").glob("rcql_sb3-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        archive.extractall(tmp_path / "site")
    assert {f"rcql_sb3/zoo_configs/{a}.yml" for a in ("rcql", "cql", "bc")} <= names
    assert {"rcql_sb3/cli/train.py", "rcql_sb3/datasets/__init__.py", "rcql_sb3/params.py"} <= names

    site_dirs = [*site.getsitepackages(), sysconfig.get_paths()["purelib"]]
    code = PROBE.format(wheel_dir=str(tmp_path / "site"), site_dirs=site_dirs)
    proc = subprocess.run(
        [sys.executable, "-I", "-S", "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    assert found["package"].startswith(str(tmp_path / "site"))
    assert found["config"] == str(tmp_path / "site" / "rcql_sb3" / "zoo_configs" / "rcql.yml")
    assert found["key"] == "rcql/hopper/medium-v0" and found["n_timesteps"] == 3000 and found["bc"]


# docs/ARCHITECTURE.md's layers, bottom up: a module imports only from its own layer or below.
LAYERS = [
    (
        "data",
        "datasets",
        "params",
        "clustering",
        "buffers",
        "online_buffers",
        "losses",
        "allocator",
        "hardware",
        "saved_zip",
        "denormals",
        "stacklevel",
        "checkpoint_errors",
        "stop_signal",
        "lazy",
    ),
    ("policies", "callbacks", "evaluation", "offline", "finetune", "checkpoint", "behavior", "compiled"),
    ("rcql", "bc"),
    ("experiment",),
    ("cli", "train", "evaluate", "plot", "collect", "sweep", "__init__"),
]


def imported_modules(path: Path) -> list[str]:
    """Every module a file imports, function-level imports included."""
    import ast

    modules = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            modules += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            modules.append(node.module)
    return modules


def test_modules_import_only_from_their_layer_or_below():
    import rcql_sb3

    package = Path(rcql_sb3.__file__).parent
    layer_of = {name: i for i, names in enumerate(LAYERS) for name in names}
    wrong = []
    for path in sorted(package.rglob("*.py")):
        top = path.relative_to(package).parts[0].removesuffix(".py")
        for module in imported_modules(path):
            parts = module.split(".")
            if parts[0] == "rcql_sb3" and len(parts) > 1 and layer_of[parts[1]] > layer_of[top]:
                wrong.append(f"{path.relative_to(package)} imports {module}")
    assert not wrong, wrong


def test_benchmarks_import_the_experiment_layer_and_below_never_the_tools():
    wrong = []
    for path in sorted((Path(__file__).resolve().parents[1] / "benchmarks").glob("*.py")):
        wrong += [f"{path.name} imports {m}" for m in imported_modules(path) if m.startswith("rcql_sb3.cli")]
    assert not wrong, wrong
