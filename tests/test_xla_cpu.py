"""pentapede.xla_cpu: the fast CPU option goes into XLA_FLAGS where it applies, never over
the user's choice, never on a CUDA host, never where XLA would end the process on it."""

import importlib.util
import os

from pentapede import xla_cpu


def test_the_option_is_added_where_this_jaxlib_knows_it():
    environ = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    assert xla_cpu.use_fast_cpu_flags(environ)
    assert environ["XLA_FLAGS"] == xla_cpu.FLAG
    environ = {**environ, "XLA_FLAGS": "--xla_cpu_enable_fast_math=false"}
    assert xla_cpu.use_fast_cpu_flags(environ)
    assert environ["XLA_FLAGS"] == f"--xla_cpu_enable_fast_math=false {xla_cpu.FLAG}"
    # the suite runs with it (conftest.py), and so do the scripts it starts
    assert xla_cpu.FLAG in os.environ["XLA_FLAGS"].split()


def test_the_users_choice_and_a_flag_xla_refuses_are_kept():
    mine = {"XLA_FLAGS": f"--{xla_cpu.OPTION}=true"}
    assert not xla_cpu.use_fast_cpu_flags(mine)
    assert mine == {"XLA_FLAGS": f"--{xla_cpu.OPTION}=true"}
    unknown = {**os.environ, "XLA_FLAGS": "--xla_no_such_flag_anywhere=1"}
    assert not xla_cpu.use_fast_cpu_flags(unknown)  # the probe died on it; nothing added
    assert unknown["XLA_FLAGS"] == "--xla_no_such_flag_anywhere=1"


def test_a_cuda_host_is_left_alone(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        xla_cpu.importlib.util,
        "find_spec",
        lambda name: object() if name in xla_cpu.CUDA_PLUGINS else real(name),
    )
    environ = {"PATH": os.environ["PATH"]}
    assert not xla_cpu.use_fast_cpu_flags(environ) and "XLA_FLAGS" not in environ
    environ["JAX_PLATFORMS"] = "cpu"  # a CUDA host told to compute on its CPU
    assert xla_cpu.use_fast_cpu_flags(environ) and environ["XLA_FLAGS"] == xla_cpu.FLAG
