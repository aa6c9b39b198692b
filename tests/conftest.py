"""Shared test set-up: persistent compilation cache, strict dtype promotion, shared instances,
and the grouping of test modules for pytest-xdist.

- The compilation cache is ``$GRASPDB_JAX_CACHE`` (test.sh sets it), else ``.jax_cache/`` at the
  repo root (git-ignored), so a second test run skips XLA compilation. The folder is exported
  in ``GRASPDB_JAX_CACHE`` so that every subprocess a test starts (the CLI, the server and its
  runs, Ray's workers) reads and writes the same cache as the test processes.
- test.sh runs the suite on two pytest-xdist workers (``--dist loadgroup``). Each test is in
  a group (:func:`group_of`): its module, or the shared set-up its module builds with others
  (:data:`GROUPS`); a whole group runs on one worker, so its module- and session-scoped
  fixtures are built once. The groups are handed out heaviest first (:data:`HEAVY_FIRST`), so
  that the last group to start is a short one.
- A new module is a group of its own with nothing to do here. Add it to :data:`GROUPS` when it
  uses a set-up another module builds (``service_db``, ``box_batch``, the ``lp_*`` fixtures),
  and to :data:`HEAVY_FIRST` when it takes more than about a minute on an empty cache. A test
  starts subprocesses with ``env=dict(os.environ, ...)`` (so they get the cache and its lock)
  and never relies on another module having run before it in the same process.
- Strict dtype promotion (as equinox's tests do): an implicit int/float or f32/f64 mix in the
  engine raises instead of silently promoting.
- Instance sets and their HiGHS references are session-scoped, so every test module shares
  one batch shape (one compilation) and HiGHS runs once per set.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


import jax
import numpy as np
import pytest

from jaxgrasp._jax import enable_compilation_cache

os.environ["GRASPDB_JAX_CACHE"] = str(
    enable_compilation_cache(os.environ.get("GRASPDB_JAX_CACHE") or ROOT / ".jax_cache")
)
jax.config.update("jax_numpy_dtype_promotion", "strict")

from tests import instances as inst_mod

#: Modules that share a set-up built once per process (a session fixture or a module-level
#: cache) run as one group, so one worker builds it. Every other module is a group of its own.
GROUPS = {
    "test_lp": "lp-set",  # lp_instances, lp_highs, lp_engine
    "test_simplex": "lp-set",
    "test_precompute": "box-batch",  # tests/_shared_box.py
    "test_inspect": "box-batch",
    "test_service": "service-db",  # tests/service_data.py
    "test_service_server": "service-db",
}
#: Single tests that share no set-up with their module: a group of their own (node id prefix).
#: (test_cli's demo is not one: it reuses the Example 3 syntheses its module ran, in-process.)
TEST_GROUPS: dict = {}
#: Groups in the order they are handed to the workers, longest first (from --durations on a
#: fresh cache; bench/README.md "The test suite"), and so that two groups that compile the same
#: programs do not start together; groups not listed follow in file order.
HEAVY_FIRST = (
    "test_cli",  # Example 3, then the demo on its programs and its syntheses (one process)
    "test_ray",
    "service-db",
    "test_pick",  # a module precompute of the box at every stable pose
    "box-batch",
    "test_capture_batch",
    "test_synthesis",
    "test_examples",
    "test_control",
    "test_robust",
    "test_collision",
    "test_open_mesh",
    "test_runs",
)


def group_of(nodeid: str) -> str:
    """The group a test runs in: TEST_GROUPS, else its module's entry in GROUPS, else its module."""
    for prefix, group in TEST_GROUPS.items():
        if nodeid == prefix or nodeid.startswith(prefix + "["):
            return group
    module = Path(nodeid.partition("::")[0]).stem
    return GROUPS.get(module, module)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """``--dist loadgroup`` by :func:`group_of`. (pytest-xdist's own loadgroup reads
    ``xdist_group`` marks by rewriting node ids, which pytest 9.2's node ids no longer allow:
    every test went to any worker.) Groups go out in collection order (HEAVY_FIRST), not
    xdist's largest-count-first."""
    if config.getvalue("dist") != "loadgroup":
        return None
    from xdist.scheduler import LoadScopeScheduling

    class GroupScheduling(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return group_of(nodeid)

    config.option.loadscopereorder = False
    return GroupScheduling(config, log)


def pytest_collection_modifyitems(config, items):
    rank = {g: i for i, g in enumerate(HEAVY_FIRST)}
    first: dict = {}
    for item in items:
        first.setdefault(group_of(item.nodeid), len(first))
    # stable: tests keep their order within a group, groups keep file order after the listed ones
    items.sort(key=lambda it: (rank.get(g := group_of(it.nodeid), len(rank)), first[g]))


def examples_json_path() -> Path:
    """The paper's numbers: the seed's examples.json ($GRASPDB_SEED, or shared/seed beside the
    checkout), else the package's verbatim copy (a test checks they are equal)."""
    env = os.environ.get("GRASPDB_SEED")
    for c in ([Path(env) / "examples.json"] if env else []) + [
        ROOT / "shared" / "seed" / "examples.json",
        ROOT.parent / "shared" / "seed" / "examples.json",
    ]:
        if c.exists():
            return c
    return ROOT / "pipeline" / "data" / "paper_examples.json"


#: The batch size of the shared LP set; tests that call the engine on other batches use this
#: size too, so the LP kernel compiles once per session.
LP_BATCH = 256
#: The batch size of the disturbance-resistance set.
RESIST_BATCH = 32


@pytest.fixture(scope="session")
def lp_instances() -> inst_mod.Instances:
    """LP_BATCH random instances (R = 20), about 1/3 with V* < 0."""
    return inst_mod.random_instances(LP_BATCH, seed=20240611)


@pytest.fixture(scope="session")
def lp_highs(lp_instances) -> dict:
    """HiGHS V*, forces, status for ``lp_instances``."""
    return inst_mod.highs_reference(lp_instances)


@pytest.fixture(scope="session")
def lp_engine(lp_instances):
    """``solve_margin`` on the whole ``lp_instances`` batch, as numpy arrays."""
    from jaxgrasp import solve_margin

    res = solve_margin(lp_instances.A_e, lp_instances.b_e, lp_instances.A_f, lp_instances.b_f)
    return {k: np.asarray(v) for k, v in res._asdict().items()}


@pytest.fixture(scope="session")
def resist_instances() -> inst_mod.Instances:
    """RESIST_BATCH random instances for the disturbance-resistance LP."""
    return inst_mod.random_instances(RESIST_BATCH, seed=77)
