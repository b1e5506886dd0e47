"""How a running stage tells the command line and the GUI where it is.

Stages report `progress(stage, fraction, message)`, each under its own name
(one of `pipeline.STAGES`) and from 0 to 1; nothing downstream rescales a
fraction or guesses a stage from a message. The pipeline's runner adds one
`StageEvent` when a stage starts, finishes or is reused from a previous result.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

Progress = Callable[[str, float, str], None]  # stage, fraction in [0, 1], message
StepProgress = Callable[[float, str], None]  # one stage's fraction and message


@dataclass(frozen=True)
class StageEvent:
    stage: str  # one of pipeline.STAGES
    kind: str  # "started" | "finished" | "reused"
    seconds: float = 0.0  # finished: the stage's time
    summary: str = ""  # finished: one line on what it made; reused: why


def for_stage(progress: Progress | None, stage: str) -> StepProgress | None:
    """`progress` as the (fraction, message) callback of one stage."""
    if progress is None:
        return None
    return lambda fraction, message="": progress(stage, float(fraction), message)
