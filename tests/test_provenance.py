"""What a figure names as its code: the commit its command started at."""

import subprocess
import types

from pentapede import cli, provenance


def test_a_command_names_the_commit_it_started_at(monkeypatch):
    """A commit made while a command runs (an evaluation takes minutes, a training run hours)
    is not the code that computed its figures: the commit is read once, when the command's
    parser is made, and what the command writes later names that one."""
    repo = {"head": "a" * 40, "changes": " M pentapede/env.py"}  # the tree as git tells it

    def run(args, **kwargs):
        out = repo["head"] if "rev-parse" in args else repo["changes"]
        return subprocess.CompletedProcess(args, 0, stdout=out + "\n", stderr="")

    provenance.commit.cache_clear()
    monkeypatch.setattr(provenance, "subprocess", types.SimpleNamespace(run=run))
    try:
        cli.Parser("a command")  # its start
        repo.update(head="b" * 40, changes="")  # the change committed while it ran
        assert provenance.commit() == "a" * 40 + "-dirty"
    finally:
        provenance.commit.cache_clear()  # the next test reads the real tree
