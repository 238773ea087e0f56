# SPDX-License-Identifier: Apache-2.0
"""The exceptions and warnings of the dpmt package (re-exported by ``dpmt``): one exception class
per dpmt_status, and the warnings that match `dpmt track`'s."""
from __future__ import annotations

import warnings

# ------------------------------------------------------------------ warnings
class TrainingMismatchWarning(UserWarning):
    """The input differs from what the model was trained on (as `dpmt track` warns): a slice
    normal far from the training normal, a slice gap other than the training gap, another
    window. Tracking goes on; the figures measured for the model do not apply. Silence with
    ``warnings.filterwarnings("ignore", category=dpmt.TrainingMismatchWarning)``."""


#: The thresholds `dpmt track` warns at (cli/track.cpp): degrees from the training normal, and
#: the fraction by which the gap may differ from the training gap.
NORMAL_WARNING_DEG = 20.0
GAP_WARNING_FRACTION = 0.1
class SpacingWarning(UserWarning):
    """A pixel size no MR slice has (outside SPACING_RANGE_MM): a size in metres or cm? The
    engine still takes it (it refuses only sizes outside 0.001..1000 mm)."""


#: Pixel sizes outside this range (mm) are a SpacingWarning.
SPACING_RANGE_MM = (0.05, 20.0)


def _mismatch(message: str) -> None:
    warnings.warn(message, TrainingMismatchWarning, stacklevel=3)


# ------------------------------------------------------------------ errors
class Error(RuntimeError):
    """A failed engine call: ``status`` (the dpmt_status value), ``name`` ("DPMT_ERR_...") and
    the engine's message."""

    def __init__(self, status: int, name: str, message: str):
        super().__init__(f"{message} ({name})")
        self.status = status
        self.name = name
        self.message = message


class InvalidArgument(Error, ValueError):
    """DPMT_ERR_INVALID_ARGUMENT: an argument out of range (size, spacing, window, ...)."""


class FileError(Error, OSError):
    """DPMT_ERR_IO: a file that cannot be opened or read."""


#: The name FileError had before 0.2 (kept so that code written for it still runs).
IOError_ = FileError


class BadModel(Error, ValueError):
    """DPMT_ERR_BAD_MODEL: a corrupt, truncated, foreign or inconsistent model file."""


class Unsupported(Error):
    """DPMT_ERR_UNSUPPORTED: a valid request this engine or CPU cannot run (e.g. bf16)."""


class OutOfMemory(Error, MemoryError):
    """DPMT_ERR_OUT_OF_MEMORY."""


class BadInput(Error, ValueError):
    """DPMT_ERR_BAD_INPUT: non-finite pixels or a wrong slice."""


class StateError(Error):
    """DPMT_ERR_STATE: a call out of order (closed handle, a session in use by another thread)."""


class SelfTestFailed(Error):
    """DPMT_ERR_SELF_TEST."""


class InternalError(Error):
    """DPMT_ERR_INTERNAL."""


_ERRORS = {1: InvalidArgument, 2: FileError, 3: BadModel, 4: Unsupported, 5: OutOfMemory, 6: BadInput,
           7: StateError, 8: SelfTestFailed, 9: InternalError}
