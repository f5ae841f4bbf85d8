"""The committed pretrained notices load (checksummed, interface 2) and drive other arms from the CLI."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from unn.cli import main
from unn.policy.notice import Notice

PRETRAINED = sorted((Path(__file__).parent.parent / "pretrained").glob("*.pt"))


def test_there_are_pretrained_notices():
    # five untuned, five of the second study, one double-catcher notice (pretrained/README.md)
    assert len(PRETRAINED) == 11


@pytest.mark.parametrize("path", PRETRAINED, ids=lambda p: p.stem)
def test_a_pretrained_notice_loads_with_its_checksum(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "has no checksum" warning
        notice = Notice.load(path)
    task = "unn/DoubleCatcher-v1" if path.stem.startswith("double_catcher") else "unn/Catcher-v1"
    assert notice.signature.task_id == task
    assert notice.signature.instruction_scale == (8.0, 8.0, 10.0)


def test_a_pretrained_notice_transfers_from_the_cli(capsys):
    assert main(["transfer", str(PRETRAINED[0]), "--robot", "arm5", "--bases", "A", "--presets", "4"]) == 0
    assert "/4 successes" in capsys.readouterr().out.replace("\n", " ")


def test_the_pretrained_double_catcher_notice_transfers_from_the_cli(capsys):
    notice = str(next(p for p in PRETRAINED if p.stem.startswith("double_catcher")))
    argv = ["transfer", notice, "--task", "double-catcher", "--robot", "arm3", "arm4", "--presets", "2"]
    assert main(argv) == 0
    assert "/2 successes" in capsys.readouterr().out.replace("\n", " ")
