"""The installed kernels package (``sv_kernels``) must not clash with PyPI's ``kernels`` (HuggingFace).

HuggingFace's ``kernels`` distribution installs a top-level ``kernels`` package. This project keeps
its Warp kernels in the folder kernels/ but installs them as ``sv_kernels`` (pyproject.toml
package-dir), so both can live in one environment. The test builds a fresh venv, installs PyPI
``kernels`` (--no-deps) and this project (--no-deps --no-build-isolation) into it, and checks from a
neutral working directory that ``kernels`` resolves to HuggingFace's package in that venv and
``sv_kernels`` / ``sv`` to this project's installed copy, neither shadowing the other.

The fresh venv uses --system-site-packages, but that exposes only the *base* interpreter's packages,
and the running interpreter is itself a venv (tox/dev) where torch, warp and setuptools live. So the
test also drops a .pth into the new venv naming the running interpreter's site-packages (plain path
lines: .pth files in there, e.g. the dev editable-install finder, are not processed, so they cannot
shadow the installed copy).
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PROBE = textwrap.dedent(
    """
    import importlib.metadata, importlib.util, os, sys, sysconfig

    site_packages = os.path.realpath(sysconfig.get_path("purelib"))
    repo = os.path.realpath(sys.argv[1])

    def inside(path, folder):
        return os.path.commonpath([os.path.realpath(path), folder]) == folder

    spec = importlib.util.find_spec("kernels")
    assert spec is not None and spec.origin, spec
    assert os.path.realpath(spec.origin) == os.path.join(site_packages, "kernels", "__init__.py"), spec.origin
    assert not inside(spec.origin, repo), spec.origin
    try:
        import kernels
    except ImportError as e:  # --no-deps: HuggingFace kernels' own deps (huggingface_hub, ...) may be absent
        if not e.name or e.name.partition(".")[0] == "kernels":
            raise
        how = f"find_spec only (import kernels needs {e.name!r}, not installed)"
        kernels_file = spec.origin
    else:
        how = "imported"
        kernels_file = kernels.__file__
        assert "site-packages" in kernels_file and os.path.basename(os.path.dirname(kernels_file)) == "kernels"
        assert os.path.realpath(kernels_file) == os.path.realpath(spec.origin)

    import sv.sweep
    import sv_kernels.fk

    for mod in (sv_kernels.fk, sv.sweep):
        assert inside(mod.__file__, site_packages) and not inside(mod.__file__, repo), mod.__file__
    assert not os.path.exists(os.path.join(site_packages, "kernels", "fk.py"))  # ours did not land in theirs
    ours = [str(f) for f in importlib.metadata.distribution("sv-bench").files]
    assert not [f for f in ours if f.startswith("kernels/")], "sv-bench installs a top-level kernels package"
    print("kernels:", how, kernels_file)
    print("sv_kernels.fk:", sv_kernels.fk.__file__)
    print("sv.sweep:", sv.sweep.__file__)
    """
)


def _run(cmd: list[str], timeout: float, cwd: Path | None = None, env=None) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)


def _tail(proc: subprocess.CompletedProcess, n: int = 1500) -> str:
    return (proc.stdout + proc.stderr)[-n:]


@pytest.mark.slow
def test_hf_kernels_and_sv_kernels_install_side_by_side(tmp_path):
    venv = tmp_path / "venv"
    made = _run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], timeout=300)
    assert made.returncode == 0, _tail(made)
    py = str(venv / "bin" / "python")
    purelib = _run([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], timeout=60)
    assert purelib.returncode == 0, _tail(purelib)
    # make the running (tox/dev venv) interpreter's packages - torch, warp, setuptools - visible there
    running = [p for p in site.getsitepackages() if not p.startswith(sys.base_prefix)]
    (Path(purelib.stdout.strip()) / "_running_env.pth").write_text("".join(f"{p}\n" for p in running))

    pip = [py, "-m", "pip", "--disable-pip-version-check"]
    # ensurepip put its own setuptools (65.x on 3.11) into the venv; drop it so the build uses the
    # running environment's one, as --no-build-isolation means (pyproject wants setuptools>=68).
    dropped = _run([*pip, "uninstall", "-y", "setuptools"], timeout=120)
    assert dropped.returncode == 0, _tail(dropped)

    wheels = tmp_path / "wheels"
    try:
        got = _run([*pip, "download", "--no-deps", "--timeout", "20", "-d", str(wheels), "kernels"], timeout=180)
    except subprocess.TimeoutExpired:
        pytest.skip("pip download kernels timed out (no network?)")
    if got.returncode != 0:
        pytest.skip(f"cannot download PyPI 'kernels' (no network?): {_tail(got, 400)}")

    # This project first: HF kernels registers a setuptools `egg_info.writers` plugin (kernels.lock)
    # that imports huggingface_hub, so with it installed --no-deps every setuptools build there fails.
    # Build from a copy: an in-tree build would write build/ and *.egg-info into the shared repo.
    src = tmp_path / "src"
    junk = shutil.ignore_patterns("__pycache__", "*.egg-info", "build", "*.pyc")
    for name in ("sv", "bench", "kernels"):
        shutil.copytree(ROOT / name, src / name, ignore=junk)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    ours = _run([*pip, "install", "--no-deps", "--no-build-isolation", str(src)], timeout=300)
    if ours.returncode != 0 and ("BackendUnavailable" in ours.stderr or "No module named 'setuptools'" in ours.stderr):
        pytest.skip(f"cannot build sv-bench without build isolation (no setuptools here): {_tail(ours, 400)}")
    assert ours.returncode == 0, _tail(ours)

    theirs = _run([*pip, "install", "--no-deps", "--no-index", *map(str, wheels.iterdir())], timeout=300)
    assert theirs.returncode == 0, _tail(theirs)

    neutral = tmp_path / "elsewhere"  # no kernels/ or sv/ folder in the working directory
    neutral.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    probe = _run([py, "-P", "-c", PROBE, str(ROOT)], timeout=300, cwd=neutral, env=env)
    assert probe.returncode == 0, _tail(probe, 4000)
    print(probe.stdout)
