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

# The largest budget the service takes by default (~6x the default's steps): for a learning job a
# test must catch running (to cancel, kill or time it out). A default learn takes 2-3 s on a fast
# machine and can end before the test gets there (a CI failure of test_service_replicas).
LONGEST_BUDGET = {"babble_steps": 20_000, "explore2_steps": 5_000, "explore3_steps": 5_000}


def _once_per_run(tmp_path_factory, worker_id, name, make, load):
    """``make(dir)`` in the first worker that asks (holding a lock), ``load(dir)`` in the others.

    ``dir`` is a directory of the run's common temporary directory (shared by pytest-xdist's
    workers); ``make`` must write ``dir/done`` last, so a worker that died half-way is not trusted.
    """
    import fcntl

    if worker_id == "master":  # not under xdist: nothing to share
        return make(tmp_path_factory.mktemp(name))
    shared = tmp_path_factory.getbasetemp().parent / name
    shared.mkdir(exist_ok=True)
    with open(shared.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (shared / "done").exists():
            return make(shared)
    return load(shared)


@pytest.fixture(scope="session")
def _paper_learned(tmp_path_factory, worker_id):
    """(model, progress events) of the session's one paper learn, learned once per run: the first
    worker learns and saves the model and the progress it reported, the others load them."""
    from planshift.learning.model import Model
    from planshift.learning.protocol import learn

    def make(d):
        events = []
        model = learn("paper", seed=PAPER_LEARN_SEED, progress=lambda stage, f: events.append([stage, f]))
        model.save(d / "model.npz")
        (d / "progress.json").write_text(json.dumps(events))
        (d / "done").write_text("")
        return model, events

    return _once_per_run(tmp_path_factory, worker_id, f"paper-seed{PAPER_LEARN_SEED}", make,
                         lambda d: (Model.load(d / "model.npz"), json.loads((d / "progress.json").read_text())))


@pytest.fixture(scope="session")
def service_data_with_model(tmp_path_factory, worker_id):
    """``copy(dest) -> model_id``: fills ``dest`` with a stopped service's data directory holding a
    ready paper/seed-0 model, learned through a real server once per run (service.testing)."""
    import shutil

    from service.testing import learned_data_dir

    def make(d):
        model_id = learned_data_dir(d / "data")
        (d / "model_id").write_text(model_id)
        (d / "done").write_text("")
        return d

    shared = _once_per_run(tmp_path_factory, worker_id, "service-paper-seed0", make, lambda d: d)

    def copy(dest):
        shutil.copytree(shared / "data", dest)
        return (shared / "model_id").read_text()

    return copy


@pytest.fixture(scope="session")
def paper_model(_paper_learned):
    """The paper-scene model of the default protocol, learn seed :data:`PAPER_LEARN_SEED`.

    Shared: a test that wants to change it must change a copy (``Model.from_bytes(m.to_bytes())``).
    """
    return _paper_learned[0]


@pytest.fixture(scope="session")
def paper_progress(_paper_learned):
    """The (stage, fraction) pairs that :func:`paper_model`'s learn reported, in order."""
    return [tuple(e) for e in _paper_learned[1]]


@pytest.fixture(scope="session")
def paper_model_path(paper_model, tmp_path_factory):
    """:func:`paper_model` saved to a file (for the CLI and the demo)."""
    path = tmp_path_factory.mktemp("paper-model") / f"paper-seed{PAPER_LEARN_SEED}.npz"
    paper_model.save(path)
    return path


@pytest.fixture(scope="session")
def paper_start():
    """The paper scene's episode-0 start (observation and joints), for single-plan tests."""
    from planshift.world.simulator import World

    return World("paper").reset(seed=0)


def copy_model(model):
    """A copy of a model a test may change without touching the shared :func:`paper_model`."""
    from planshift.learning.model import Model

    return Model.from_bytes(model.to_bytes())


def drive_to(scene, model, episode, true_index, q, **controller_options):
    """Plan and roll out in DART: object ``true_index`` (unpermuted) to ``q``, from ``episode``'s start.

    Returns the controller, its last step's report and the final error in the true position.
    """
    from planshift.planning.controller import Controller
    from planshift.planning.planner import plan
    from planshift.world.simulator import World

    world = World(scene)
    obs = world.reset(seed=episode)
    perm = list(scene.observation.permutation or range(scene.n_observations))
    col = perm.index(true_index)
    p = plan(model, observation=obs.y, joints=obs.theta, target={col: q})
    ctl = Controller(model, p, max_steps=600, **controller_options)
    while True:
        r = ctl.step(obs.y, obs.theta)
        if r["done"]:
            return ctl, r, abs(float(obs.y_true[perm][col]) - q)
        obs = world.step(r["dtheta"])


def assert_same_learn(a, b):
    """Two learned models are the same learn: every array bit for bit, every header value and the
    summary, timings aside (tests/test_service_e2e.py: the service's learn against the library's)."""
    from planshift.learning import modelio

    meta_a, arrays_a = modelio.split(a.to_tree())
    meta_b, arrays_b = modelio.split(b.to_tree())
    assert meta_a.pop("timings").keys() == meta_b.pop("timings").keys()
    assert meta_a == meta_b
    assert sorted(arrays_a) == sorted(arrays_b)
    for name, x in arrays_a.items():
        y = arrays_b[name]
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    s_a, s_b = a.summary(), b.summary()
    s_a.pop("timings"), s_b.pop("timings")
    assert s_a == s_b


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


# ----------------------------------------------------------------------------- the order of the run
# The longest modules first (wall times of a two-worker run, 2026-12-20), so that with
# `make test`'s `-n 2 --dist loadfile --no-loadscope-reorder` no long module is left for the end
# while the other worker idles.  The paper model's users are spread out: the first of them learns
# it (tests/conftest.py `_paper_learned`) while the other worker runs a module that does not need
# it.  Modules not listed keep their order, after these.  Only the order changes, never the set.
LONGEST_FIRST = [
    "test_tasks.py", "test_service_e2e.py", "test_family.py", "test_service_replicas.py",
    "test_learn_plan.py", "test_service_defects.py", "test_cli_newcomer.py", "test_generalisation_bench.py",
    "test_modes.py", "test_client.py", "test_service_schemathesis.py", "test_learn_defects.py",
    "test_service_api.py", "test_failure_paths.py", "test_babble.py", "test_svm.py", "test_replay.py",
    "test_service_quiet_polls.py", "test_mapping.py", "test_figures.py",
]


def pytest_collection_modifyitems(session, config, items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a module's own order holds
