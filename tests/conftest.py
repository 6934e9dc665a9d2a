import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def shared_robots_dir() -> Path | None:
    value = os.environ.get("SV_BENCH_ROBOTS_DIR")
    return Path(value) if value and Path(value).is_dir() else None


@pytest.fixture
def cad_dir():
    path = shared_robots_dir()
    if path is None:
        pytest.skip("SV_BENCH_ROBOTS_DIR does not point at the CAD robots folder")
    return path


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    # 2-core CI: torch's intra-op threads fight the test runner; one thread is faster here.
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(autouse=True)
def _isolated(tmp_path, monkeypatch):
    # Every test gets its own cache, data folder and tracking store.
    monkeypatch.setenv("SV_BENCH_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("SV_BENCH_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("SV_BENCH_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    monkeypatch.setenv("MPLBACKEND", "Agg")


def write_urdf(path: Path, links: list[dict]) -> Path:
    """A chain base -> l1 -> ... of revolute joints; links[i] = {xyz, rpy, axis, geometry, lower, upper}.

    geometry is URDF XML for one <geometry> element content, e.g. '<sphere radius="0.1"/>',
    plus an optional 'geom_xyz' origin of that element in the link frame.
    """
    parts = ['<?xml version="1.0"?>', '<robot name="test">', '<link name="base"/>']
    parent = "base"
    for i, spec in enumerate(links, start=1):
        name = f"l{i}"
        geom = spec.get("geometry")
        gxyz = spec.get("geom_xyz", "0 0 0")
        body = ""
        if geom:
            body = (f'<visual><origin xyz="{gxyz}" rpy="0 0 0"/><geometry>{geom}</geometry></visual>'
                    f'<collision><origin xyz="{gxyz}" rpy="0 0 0"/><geometry>{geom}</geometry></collision>')
        parts.append(f'<link name="{name}">{body}</link>')
        jtype = spec.get("type", "revolute")
        parts.append(
            f'<joint name="j{i}" type="{jtype}"><parent link="{parent}"/><child link="{name}"/>'
            f'<origin xyz="{spec.get("xyz", "0 0 0")}" rpy="{spec.get("rpy", "0 0 0")}"/>'
            f'<axis xyz="{spec.get("axis", "0 0 1")}"/>'
            f'<limit lower="{spec.get("lower", -3.2)}" upper="{spec.get("upper", 3.2)}" effort="1" velocity="1"/></joint>'
        )
        parent = name
    parts.append("</robot>")
    path.write_text("\n".join(parts))
    return path


def fake_study(storage: str, name: str, **changes) -> None:
    """A study as `sv-bench tune` records it (sv_config, one complete trial), with some fields changed."""
    import optuna

    study = optuna.create_study(study_name=name, storage=storage, direction="maximize")
    cfg = {"kind": "baseline", "robot": "kuka", "datasize": 10, "epochs": 8, "seed": 0, "dataset_hash": "",
           "source": "", "hl": None, "batch_choices": [1, 2, 4]}
    study.set_user_attr("sv_config", {**cfg, **changes})
    dist = {"lr": optuna.distributions.FloatDistribution(1e-3, 1, log=True),
            "batch_size": optuna.distributions.CategoricalDistribution([1, 2, 4]),
            "adagrad_init": optuna.distributions.FloatDistribution(1e-3, 1, log=True)}
    study.add_trial(optuna.trial.create_trial(params={"lr": 0.05, "batch_size": 2, "adagrad_init": 0.2},
                                              distributions=dist, value=50.0))
