"""The suite's compiler settings (tests/conftest.py): jax's public configuration, and an XLA flag
only where XLA accepts it."""

import os

import jax
from conftest import _xla_accepts, llvm_level


def test_the_probe_rejects_a_flag_xla_does_not_know():
    assert not _xla_accepts("--xla_maxent_jax_no_such_flag=1")


def test_the_suite_compiles_without_llvm_optimisations():
    assert os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] == "1"
    assert jax.config.read("jax_disable_most_optimizations") is True


def test_llvm_level_switches_and_restores():
    with llvm_level(1):
        assert jax.config.read("jax_disable_most_optimizations") is False
        with llvm_level(0):
            assert jax.config.read("jax_disable_most_optimizations") is True
        assert jax.config.read("jax_disable_most_optimizations") is False
    assert jax.config.read("jax_disable_most_optimizations") is True
