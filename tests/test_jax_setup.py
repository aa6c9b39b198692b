"""jaxgrasp._jax: what importing the engine adds to XLA_FLAGS (read once, when JAX's backends
start), so the flag logic is tested on the environment alone, without a new process."""

from __future__ import annotations

import importlib.metadata

import pytest

from jaxgrasp import _jax

FLAG = "--xla_cpu_use_fusion_emitters=false"


@pytest.fixture
def jaxlib_version(monkeypatch):
    def set_version(v: str) -> None:
        real = importlib.metadata.version
        monkeypatch.setattr(importlib.metadata, "version", lambda name: v if name == "jaxlib" else real(name))

    monkeypatch.delenv("GRASPDB_XLA_DEFAULTS", raising=False)
    return set_version


def test_loop_emitters_added_on_the_measured_jaxlib(monkeypatch, jaxlib_version):
    jaxlib_version("0.10.2")
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    _jax._cpu_compiler_flags()
    assert _jax.os.environ["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2", FLAG]
    _jax._cpu_compiler_flags()  # a second import (a subprocess inherits the variable): not twice
    assert _jax.os.environ["XLA_FLAGS"].split().count(FLAG) == 1


@pytest.mark.parametrize(
    "version, env, flags",
    [
        ("0.9.1", {}, ""),  # another jaxlib: XLA aborts on a flag it does not know, so none
        ("0.10.2", {"GRASPDB_XLA_DEFAULTS": "1"}, ""),  # the user keeps XLA's defaults
        ("0.10.2", {}, "--xla_cpu_use_fusion_emitters=true"),  # the user's own choice wins
    ],
)
def test_loop_emitters_left_out(monkeypatch, jaxlib_version, version, env, flags):
    jaxlib_version(version)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("XLA_FLAGS", flags)
    _jax._cpu_compiler_flags()
    assert _jax.os.environ["XLA_FLAGS"] == flags


def test_this_process_compiles_with_them():
    if _jax._jaxlib_major_minor() not in _jax.CPU_COMPILER_FLAGS_JAXLIB:
        pytest.skip("jaxlib without the measured flags")
    assert "xla_cpu_use_fusion_emitters" in _jax.os.environ.get("XLA_FLAGS", "")  # ours, or the user's
