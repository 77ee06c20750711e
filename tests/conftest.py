import io
import json
import os
import sys
import zipfile

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


# ----------------------------------------------------------------------------- real PostgreSQL and Redis
@pytest.fixture(scope="session")
def postgres():
    """A PostgreSQL cluster from the Debian package's binaries, for the whole run (a fresh database per use)."""
    from service.testing import PostgresServer

    with PostgresServer() as pg:
        yield pg


@pytest.fixture(scope="session")
def redis_server():
    from service.testing import RedisServer

    with RedisServer() as r:
        yield r


@pytest.fixture(scope="session")
def store_env(request):
    """``store_env("sqlite")`` -> {} (the default: SQLite in the data directory);
    ``store_env("postgresql")`` -> {"PLANSHIFT_DATABASE_URL": a fresh database}."""
    def make(backend: str) -> dict:
        if backend == "sqlite":
            return {}
        assert backend == "postgresql", backend
        return {"PLANSHIFT_DATABASE_URL": request.getfixturevalue("postgres").new_database()}

    return make


@pytest.fixture(scope="session")
def paper():
    from planshift.world.scene import load_scene

    return load_scene("paper")


def push_hand_along(world, scene, obs, direction, length, step=0.01):
    """Drive the hand in a straight line with the true IK (ground truth helper for tests)."""
    from planshift.world.oracle import inverse

    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    start = obs.y_true[:2].copy()
    for k in range(1, int(round(length / step)) + 1):
        goal = start + direction * step * k
        theta, _ = inverse(scene, goal, obs.theta)
        obs = world.step(theta - obs.theta)
    return obs


# The learn seed of the paper-scene model shared by the end-to-end tests (learning takes ~10 s, so
# it is learned once per session).  Chosen for stability, measured on commit 8959043: Tasks 2 and 3
# succeed from the initial states of rollout seeds 0, 2 and 3 with exactly the planned modes (seed 1:
# Task 3 succeeds after 3 re-plans); mode 2 is kept in 91 % of exploration step 3.  Learn seed 2,
# for comparison, never pushed the disc near 1.9 and refuses Task 3.  The service learns the same
# seed through its API (tests/test_service_e2e.py).
PAPER_LEARN_SEED = 0


@pytest.fixture(scope="session")
def paper_model():
    """The paper-scene model of the default protocol, learn seed :data:`PAPER_LEARN_SEED`.

    Shared: a test that wants to change it must change a copy (``Model.from_bytes(m.to_bytes())``).
    """
    from planshift.learning.protocol import learn

    return learn("paper", seed=PAPER_LEARN_SEED)


@pytest.fixture(scope="session")
def paper_model_path(paper_model, tmp_path_factory):
    """:func:`paper_model` saved to a file (for the CLI and the demo)."""
    path = tmp_path_factory.mktemp("paper-model") / f"paper-seed{PAPER_LEARN_SEED}.npz"
    paper_model.save(path)
    return path


def first_visits(modes):
    """The modes of an executed sequence in the order each was first entered.

    A contact that slips and is regained, or a step of a slow push that observation noise hides,
    makes the executed sequence revisit a mode, e.g. [[0], [0, 1], [0], [0, 1], [0, 1, 2]]; the
    order of first visits still says whether the modes were passed through as planned.
    """
    out = []
    for m in modes:
        if m not in out:
            out.append(m)
    return out


def read_header(data: bytes) -> dict:
    """The JSON header (``__meta__``) of a model file's bytes."""
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return json.loads(z["__meta__"].tobytes().decode())


def with_header(data: bytes, header: dict) -> bytes:
    """The same npz with ``__meta__`` replaced (every other member copied byte for byte)."""
    buf = io.BytesIO()
    np.save(buf, np.frombuffer(json.dumps(header).encode(), dtype=np.uint8), allow_pickle=False)
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            dst.writestr(item, buf.getvalue() if item.filename == "__meta__.npy" else src.read(item.filename))
    return out.getvalue()
