# SPDX-License-Identifier: Apache-2.0
"""dpmt_ref: Python reference for dpmt (simulator, geometry, preprocessing).

Modules: ``geometry`` (angle-axis / matrix / Euler helpers, geodesic error),
``preprocess`` (slice whitening, canvas resampling), ``simulator`` (simulated
acquisitions, docs/DESIGN.md sections 2, 3, 6), ``simulate`` (command-line tool).
"""
