"""The committed pretrained notices load (checksummed, interface 2) and drive other arms from the CLI."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from unn.cli import main
from unn.policy.notice import Notice

PRETRAINED = sorted((Path(__file__).parent.parent / "pretrained").glob("*.pt"))


def test_there_are_pretrained_notices():
    assert len(PRETRAINED) == 10  # five untuned, five of the second study (pretrained/README.md)


@pytest.mark.parametrize("path", PRETRAINED, ids=lambda p: p.stem)
def test_a_pretrained_notice_loads_with_its_checksum(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "has no checksum" warning
        notice = Notice.load(path)
    assert notice.signature.task_id == "unn/Catcher-v1"
    assert notice.signature.instruction_scale == (8.0, 8.0, 10.0)


def test_a_pretrained_notice_transfers_from_the_cli(capsys):
    assert main(["transfer", str(PRETRAINED[0]), "--robot", "arm5", "--bases", "A", "--presets", "4"]) == 0
    assert "/4 successes" in capsys.readouterr().out.replace("\n", " ")
