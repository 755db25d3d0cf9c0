"""A short soak: 5 simulated minutes at 250 Hz through the daemon pipeline (in memory, see
pi_tools/reliability/soak.py). Memory growth stays bounded and the weights finite and bounded
throughout; the long soak is ``scripts/soak``."""

import logging
import math

import numpy as np
import pytest

from pi_tools.reliability.soak import soak
from service.estimator import Estimator

pytestmark = pytest.mark.slow


def test_five_simulated_minutes_at_250_hz():
    levels = [logging.getLogger(n).level for n in ("pi_observer", "service")]
    res = soak(300.0, wall_limit_s=300.0, sample_s=30.0, warmup_s=30.0)
    print("\n" + "\n".join(res.lines()))
    assert [logging.getLogger(n).level for n in ("pi_observer", "service")] == levels  # quiet only while it ran
    assert res.stopped_by == "the simulated duration"
    assert res.estimates >= 0.95 * 250 * 300
    assert res.growth_mb < 5.0  # after the warm-up (20 MB allowed over 24 h: scripts/soak)
    lo, hi = Estimator().flight_config.bounds()
    for s in res.samples:
        assert math.isfinite(s.w_norm) and s.w_absmax <= float(np.max(np.abs(np.concatenate([lo, hi]))))
        assert s.queue_max <= 1  # drained after every datagram
    errs = [s.err_rms_mps for s in res.samples[1:] if s.err_rms_mps is not None]
    assert errs and max(errs) < 0.5
    assert res.summary.sink_errors == {} and res.summary.queue_drops == 0
