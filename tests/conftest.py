"""Shared test set-up: persistent compilation cache, strict dtype promotion, shared instances.

- The compilation cache lives in ``.jax_cache/`` at the repo root (git-ignored), so a second
  test run skips XLA compilation.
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

enable_compilation_cache(ROOT / ".jax_cache")
jax.config.update("jax_numpy_dtype_promotion", "strict")

from tests import instances as inst_mod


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
