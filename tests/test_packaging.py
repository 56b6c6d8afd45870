"""Packaging checks: the built wheel installs and works outside the repository.

`envs/`, `losses/` and `conf/` sit at the repository top level but are shipped as
`code_torchrl.envs`, `code_torchrl.losses` and `code_torchrl.conf` (see
`[tool.setuptools]` in pyproject.toml). These tests build the wheel from a clean copy
of the source tree, install it into a brand-new virtual environment and import it
from a directory outside the repository, so a mistake in the package mapping or in
the package data shows up here rather than on a user's machine.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import venv
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Source folder -> import path inside the wheel (mirrors pyproject.toml).
PACKAGE_DIRS = {
    "code_torchrl": "code_torchrl",
    "envs": "code_torchrl/envs",
    "losses": "code_torchrl/losses",
    "conf": "code_torchrl/conf",
}

_COPY_IGNORE = shutil.ignore_patterns(
    ".git",
    ".venv",
    "build",
    "dist",
    "*.egg-info",
    "__pycache__",
    "*.pyc",
    ".pytest_cache",
    ".hypothesis",
    "runs",
    "outputs",
    "multirun",
)


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in {"PYTHONPATH", "PYTHONHOME", "PYTHONWARNINGS", "PYTHONSTARTUP"}}
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


def _run(cmd: list[str], cwd: Path, **kw) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=_clean_env(), capture_output=True, text=True, **kw)
    shown = " ".join(cmd)
    shown = shown if len(shown) <= 200 else shown[:200] + " ..."
    assert proc.returncode == 0, (f"`{shown}` exited {proc.returncode}\n"
                                  f"stdout:\n{proc.stdout[-4000:]}\nstderr:\n{proc.stderr[-4000:]}")
    return proc


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """Build the wheel from a clean copy of the source tree (no stale build/ leaks in)."""
    root = tmp_path_factory.mktemp("pkg")
    src = root / "src"
    shutil.copytree(REPO, src, ignore=_COPY_IGNORE)
    out = root / "wheelhouse"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--wheel-dir", str(out), str(src)], cwd=root)
    wheels = sorted(out.glob("code_torchrl-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def test_wheel_layout(wheel: Path):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/", 1)[0] for n in names}
    dist_info = {t for t in top if t.endswith(".dist-info")}
    assert top - dist_info == {"code_torchrl"}, f"unexpected top-level entries in the wheel: {sorted(top - dist_info)}"
    for bad in ("envs/", "losses/", "conf/"):
        assert not any(n.startswith(bad) for n in names), f"wheel installs a top-level {bad!r}"

    # Every Python module, YAML config and C++ source of the source folders is shipped.
    missing = []
    for folder, target in PACKAGE_DIRS.items():
        for f in (REPO / folder).rglob("*"):
            if "__pycache__" in f.parts or f.suffix not in {".py", ".yaml", ".cpp"}:
                continue
            rel = f.relative_to(REPO / folder).as_posix()
            if f"{target}/{rel}" not in names:
                missing.append(f"{folder}/{rel}")
    assert not missing, f"source files missing from the wheel (add their packages to pyproject.toml): {missing}"

    (entry_points,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert "code-train = code_torchrl.train:main" in text


def test_wheel_installs_and_imports_outside_repo(wheel: Path, tmp_path: Path):
    # A fresh, isolated venv (no system site-packages, no pip of its own) ...
    target = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False, clear=True, symlinks=os.name != "nt").create(target)
    tpy = target / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    tsite = Path(
        _run([str(tpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp_path).stdout.strip()
    )

    # ... whose dependencies (torch, torchrl, ...) resolve from the running interpreter's
    # site-packages, appended to sys.path *after* the fresh venv's own site-packages by
    # a .pth file, so nothing is downloaded and the installed wheel wins over the
    # editable checkout. Paths listed in a .pth are appended without processing their
    # own .pth files, so the editable-install finder of the running venv stays inactive.
    deps = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    (tsite / "zz_deps_from_test_runner.pth").write_text("".join(f"{p}\n" for p in deps))

    _run([sys.executable, "-m", "pip", "--python", str(tpy), "install", "--no-deps", "--no-index", str(wheel)],
         cwd=tmp_path)
    assert (target / ("Scripts" if os.name == "nt" else "bin") / "code-train").exists() or os.name == "nt"

    check = textwrap.dedent(
        f"""
        from pathlib import Path
        import importlib.resources as r
        import code_torchrl, code_torchrl.envs, code_torchrl.losses, code_torchrl.conf
        from code_torchrl.envs import SwarmAvoidanceEnv
        venv = Path({str(target)!r}).resolve()
        for mod in (code_torchrl, code_torchrl.envs, code_torchrl.losses, code_torchrl.conf):
            assert venv in Path(mod.__file__).resolve().parents, (mod.__name__, mod.__file__)
        conf = r.files("code_torchrl.conf")
        assert conf.joinpath("env", "2u1o.yaml").is_file(), "conf/env/2u1o.yaml missing from the installed package"
        print("ok")
        """
    )
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    proc = _run([str(tpy), "-c", check], cwd=run_dir)
    assert proc.stdout.strip().endswith("ok")


def test_import_is_quiet(tmp_path: Path):
    """Importing the public packages prints nothing under the default warning filters."""
    proc = _run(
        [sys.executable, "-c", "import code_torchrl, code_torchrl.envs, code_torchrl.losses"],
        cwd=tmp_path,
    )
    assert proc.stdout == "", proc.stdout
    assert proc.stderr == "", proc.stderr
