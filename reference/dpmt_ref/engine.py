# SPDX-License-Identifier: Apache-2.0
"""The C engine for the reference tools: the ``dpmt`` Python package (<repo>/dpmt), taken from
the source tree when it is not installed. The library is found at $DPMT_LIB, else
<repo>/build/libdpmt.so (built by `scripts/build.sh`), as the package documents."""
from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

try:
    import dpmt as _dpmt
except ModuleNotFoundError:  # not installed: the source tree's package
    sys.path.insert(0, str(REPO))
    import dpmt as _dpmt

Model = _dpmt.Model
Session = _dpmt.Session
Result = _dpmt.Result
EngineError = _dpmt.Error
