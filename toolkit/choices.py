"""Preset names a user chooses from (CLI choices), one enum each, light to import; the modules
that own the presets key their tables by these values (a test checks that they agree)."""

from __future__ import annotations

from enum import Enum

DEFAULT_SPLIT = (2, 2)  # the paper's split (--split k,j): the first two layers front, the last two rear


class SimPreset(str, Enum):
    ROOM = "room"
    FAST = "fast"
    DARK = "dark"
    HDR = "hdr"
    PEOPLE = "people"
    PEOPLE_REAL = "people-real"
    BOARD = "board"


class ModelPreset(str, Enum):
    """Network sizes (and their pretraining presets)."""

    TINY = "tiny"
    SMALL = "small"
    E2VID = "e2vid"


class RetrainPreset(str, Enum):
    """``quick``: the default recipe sized for a laptop CPU (docs/privacy.md); ``paper``: the
    paper's (Adam 1e-4, batch 2, 10 epochs; hours on a CPU); ``tiny``: tests."""

    QUICK = "quick"
    PAPER = "paper"
    TINY = "tiny"
