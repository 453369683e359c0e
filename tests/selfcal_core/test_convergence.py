import numpy as np

from selfcal_core import se3
from selfcal_core.config import ConvergenceConfig, FilterConfig
from selfcal_core.convergence import ConvergenceMonitor, consistency

CFG = ConvergenceConfig()
T0 = se3.pose_from_xyz_rpy([0.3, -0.1, 0.7, 0.1, -0.2, 3.1])


def particle_set(std, n=4000, seed=0, center=T0):
    rng = np.random.default_rng(seed)
    return se3.compose(center, se3.pose_from_xyz_rpy(rng.normal(size=(n, 6)) * std))


def stats(particles):
    mean = se3.weighted_mean(particles)
    return mean, se3.tangent_variance(particles, mean=mean)


def test_confidence_follows_the_spread_of_constructed_sets():
    tight = particle_set([0.002] * 3 + [0.004] * 3)
    loose_yaw = particle_set([0.002] * 3 + [0.004, 0.004, 0.05])
    for parts, want in [(tight, True), (loose_yaw, False)]:
        mon = ConvergenceMonitor(CFG, FilterConfig())
        mean, var = stats(parts)
        assert mon.update(mean, var, np.zeros(0), np.zeros(0)).confident is want


def test_the_verifier_reads_the_information_where_the_config_asks_and_the_update_has_it():
    """C from the particles' spread (10 cm here) or, with convergence.confidence = "information",
    from the refined estimate's 1-sigma (1 mm); before six contacts an update carries none, and
    the particles' spread decides."""
    import dataclasses

    import pytest

    from selfcal_core.calibrate import Update, Verifier
    from selfcal_core.config import CalibrationConfig
    from selfcal_core.particle_filter import StepResult

    wide = StepResult(T0, np.eye(6) * 0.1**2, 100.0, 0.0, 1)
    plain = Update(1, wide, np.zeros(0), np.zeros(0, dtype=np.int32), 1.0, 0.0, np.zeros((0, 7)))
    informed = dataclasses.replace(plain, refined=se3.compose(T0, se3.pose_from_xyz_rpy([0.01, 0, 0, 0, 0, 0])),
                                   information_std=np.full(6, 1e-3))
    info_cfg = CalibrationConfig().replace(**{"convergence.confidence": "information"})
    assert Verifier(info_cfg).handle(informed).confident
    particles_cfg = CalibrationConfig().replace(**{"convergence.confidence": "particles"})
    assert not Verifier(particles_cfg).handle(informed).confident  # the paper's C: the particles
    assert not Verifier(info_cfg).handle(plain).confident
    v = Verifier(info_cfg).handle(informed)
    np.testing.assert_allclose(v.std, 1e-3)  # the verdict reports the spread it judged
    with pytest.raises(ValueError, match="convergence.confidence.*'sample'"):
        ConvergenceConfig(confidence="sample")


def test_stability_needs_a_full_window_of_steady_estimates():
    mon = ConvergenceMonitor(CFG, FilterConfig())
    parts = particle_set([0.002] * 3 + [0.004] * 3)
    mean, var = stats(parts)
    verdicts = [mon.update(mean, var, np.zeros(0), np.zeros(0)) for _ in range(CFG.window)]
    assert [v.stable for v in verdicts] == [False] * (CFG.window - 1) + [True]
    # the estimate jumps by 1 cm: unstable until the window has passed it
    moved = se3.compose(mean, se3.pose_from_xyz_rpy([0.01, 0, 0, 0, 0, 0]))
    assert not mon.update(moved, var, np.zeros(0), np.zeros(0)).stable


def test_spread_stability_growth_passes_a_narrowing_spread_and_fails_a_widening_one():
    """A touch that narrows z from 5 to 2 mm: unstable under the paper's range rule, stable
    under "growth"; the same change the other way round fails both."""
    narrowing = [np.array([4e-3, 4e-3, s, 5e-3, 5e-3, 5e-3]) ** 2 for s in (5e-3, 4e-3, 2e-3)]
    for rule, order, want in [("range", 1, False), ("growth", 1, True), ("range", -1, False), ("growth", -1, False)]:
        mon = ConvergenceMonitor(ConvergenceConfig(spread_stability=rule), FilterConfig())
        for var in narrowing[::order]:
            v = mon.update(T0, var, np.zeros(0), np.zeros(0))
        assert v.stable is want, (rule, order)


def test_stability_reacts_to_rotation_jumps_across_the_euler_wrap():
    mon = ConvergenceMonitor(CFG, FilterConfig())
    var = np.full(6, 1e-6)
    a = se3.pose_from_xyz_rpy([0, 0, 0, 0, 0, np.pi - 1e-3])
    b = se3.pose_from_xyz_rpy([0, 0, 0, 0, 0, -np.pi + 1e-3])  # 2 mrad away, not 2 pi
    for T in (a, b, a):
        v = mon.update(T, var, np.zeros(0), np.zeros(0))
    assert v.stable


def test_consistency_thresholds():
    c = np.array([1, 1, 0, 0])
    assert consistency(np.array([0.004, -0.01, 0.02, -0.004]), c, 0.005)
    assert not consistency(np.array([0.006, 0.0, 0.02, 0.0]), c, 0.005)  # contact predicted too far
    assert not consistency(np.array([0.0, 0.0, 0.02, -0.005]), c, 0.005)  # free event predicted deep inside
    assert consistency(np.zeros(0), np.zeros(0), 0.005)


def test_sigma_rule_and_termination():
    fcfg = FilterConfig()
    mon = ConvergenceMonitor(CFG, fcfg)
    mean, var = stats(particle_set([0.001] * 3 + [0.002] * 3))
    contact = np.array([1, 1, 0])
    good, bad = np.array([0.001, -0.002, 0.03]), np.array([0.02, 0.0, 0.03])
    # confident but contradicted: sigma grows by alpha, the count resets
    v = mon.update(mean, var, bad, contact)
    assert v.confident and not v.consistent and np.isclose(v.sigma_scale, CFG.alpha)
    # confident, consistent, but not yet stable (window): sigma unchanged
    v = mon.update(mean, var, good, contact)
    assert np.isclose(v.sigma_scale, CFG.alpha) and v.consecutive == 0
    scales = []
    for _ in range(CFG.window + CFG.consecutive):
        v = mon.update(mean, var, good, contact)
        scales.append(v.sigma_scale)
        if v.terminate:
            break
    assert v.terminate and v.consecutive == CFG.consecutive
    # stable and consistent: sigma shrank by beta per iteration, never below the floor
    assert scales[-1] < scales[0] and scales[-1] >= fcfg.sigma_scale_min
    assert np.isclose(scales[1] / scales[0], CFG.beta)


def _verdicts(counts):
    from selfcal_core.types import Verdict

    return [Verdict(i + 1, c > 0, c > 0, c > 0, c, 1.0, c >= 5, np.zeros(6)) for i, c in enumerate(counts)]


def test_the_stop_rule_checks_after_one_in_a_row_and_counts_again_after_a_failed_check():
    from selfcal_core.calibrate import StopRule
    from selfcal_core.config import CalibrationConfig

    counts = [0, 1, 2, 3, 4, 5, 6, 0, 1]  # the verifier's consecutive count, action by action
    gated = StopRule(CalibrationConfig())
    assert [gated.take(v) for v in _verdicts(counts[:2])] == [False, True]
    gated.resume()  # the checks after action 2 failed: its streak no longer counts
    assert [gated.take(v) for v in _verdicts(counts)[2:4]] == [True, True]  # one action since, in a row
    paper = StopRule(CalibrationConfig().replace(**{"validation.check_after": 0}))
    assert [paper.take(v) for v in _verdicts(counts)] == [c >= 5 for c in counts]
    none = StopRule(CalibrationConfig().replace(**{"validation.touches": 0}))  # nothing to check with
    assert not none.gated and [none.take(v) for v in _verdicts(counts)] == [c >= 5 for c in counts]
    ungated = StopRule(CalibrationConfig().replace(**{"validation.check_after": 2}))
    assert [ungated.take(v) for v in _verdicts(counts[:3])] == [False, False, True]
    ungated.ungate()  # no check could be planned: the paper's count, the streak kept
    assert [ungated.take(v) for v in _verdicts(counts)[3:6]] == [False, False, True]
