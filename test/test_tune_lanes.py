"""The tuner's scores take the kernel's lane groups, also with a published consider term.

``published_gyro_scale_sigma`` changes only the published covariance, so the tuner, which
scores estimates alone, drops it (``tune._mode_settings``): the scores are those of the sets
with the term, and the sets run on the lanes (which carry no gyro scale sensitivity).
"""

import numpy as np
import pytest

from conftest import BAGS_DIR, CONFIG_DIR
from estimator import tune
from estimator.filter import _kernel
from estimator.filter.kernel import KernelFilter
from estimator.params import load_settings


@pytest.mark.parametrize('mode', ['9d', '6d'])
def test_scores_with_the_consider_term_run_on_the_lanes(mode):
    bag = tune.prepare_bag(BAGS_DIR / 'auv_waves')
    fs, _ = load_settings([CONFIG_DIR / 'auv_waves.yaml'])
    sets = [fs.replaced(accel_noise=float(a), published_gyro_scale_sigma=0.003)
            for a in np.geomspace(0.05, 0.5, 8)]
    before = _kernel.lane_steps()
    got = tune.score_sets(bag, sets, mode)
    assert _kernel.lane_steps() > before        # the group ran on the lanes
    # the same sets with the term, run as they are (no lanes: V tracked), scored alike
    with_term = [s.replaced(use_mag=False) if mode == '6d' else s for s in sets]
    res = KernelFilter(with_term, bag.node_settings).run(
        bag.events, record=bag.record_events, record_mode='q')
    want = tune.score_estimates(res.record.transpose(0, 2, 1), bag, mode)
    assert np.all(np.isfinite(want))
    assert np.array_equal(got, want)
