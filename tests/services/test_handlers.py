"""One loop of Alg. 1: the events of a run recorded by the in-process loop (`run_calibration`,
as `selfcal calibrate` runs it) through the services' handlers (planner, estimator and
verifier handlers, the launcher's follower) joined by their protobuf messages, as the processes
exchange them over Zenoh, give the same commands, ActionRecords and stop reason."""

import dataclasses
import json

import numpy as np
import pytest

from replay.replay import replay
from selfcal_core import se3
from selfcal_core.calibrate import prepare, run_calibration
from selfcal_core.config import CalibrationConfig
from selfcal_core.drivers import DriverContext, make_driver
from selfcal_core.environment import load_environment
from selfcal_core.objects import BUILTIN_OBJECTS
from selfcal_core.particle_filter import FilterModel
from selfcal_core.robot import RobotModel
from selfcal_core.types import ContactEvents, Outcome
from services.cli.progress import quality_lines
from services.estimator import EstimatorHandler
from services.wire.follower import RunFollower
from services.wire.mcap import Recording
from services.planner import Absences, PlannerHandler
from services.verifier import VerifierHandler
from services.wire import codec
from services.wire.proto import selfcal_v1_pb2 as pb

SEED = 2


class Recorded:
    """A TouchDriver that runs each command on the kinematic simulator and keeps the command and
    the events it gave."""

    def __init__(self, driver):
        self.driver, self.commands, self.events = driver, [], {}

    def execute(self, cmd):
        self.commands.append(cmd)
        self.events[cmd.action] = self.driver.execute(cmd)
        return self.events[cmd.action]

    def stats(self):
        return {}

    def go_home(self):
        self.driver.go_home()

    def close(self):
        pass


def _calibrate(spread: float = 0.15, **keys):
    """A calibration in this process (the loop `selfcal calibrate` runs) from a guess within
    `spread` (m and rad per axis) of the truth, recorded."""
    # a short, loose stability window, so that the verifier changes sigma_t within a few actions:
    # the estimator must take it from the previous action's verdict, in process as in the service
    loose = {f"convergence.{k}": v for k, v in (("window", 2), ("eps_mean_trans", 0.05), ("eps_mean_rot", 0.1),
                                                ("eps_std_trans", 0.05), ("eps_std_rot", 0.1))}
    cfg = CalibrationConfig().replace(**{"filter.particles": 3000, "sdf.resolution": 0.004, "max_actions": 6,
                                         "initial_error_trans": spread, "initial_error_rot": spread, **loose, **keys})
    env = load_environment([("table", se3.IDENTITY)])
    robot = RobotModel.load(cfg.robot)
    T_true = BUILTIN_OBJECTS["table"].default_T_world_base
    rng = np.random.default_rng(SEED)
    T_guess = se3.compose(T_true, se3.pose_from_xyz_rpy(rng.uniform(-1, 1, 6) * spread))
    setup = prepare(cfg, env, robot, T_guess)
    driver = Recorded(make_driver("kinematic", DriverContext(robot, env, cfg, SEED, T_true)))
    records, choices = [], []
    result = run_calibration(setup, driver, T_guess, SEED, T_true, progress=records.append,
                             observer=lambda *action: choices.append(action[-1]))
    return setup, T_guess, T_true, driver, records, result, choices


@pytest.fixture(scope="module")
def run():
    """Choosing of four feasible touches the most score per second (actions.rate_among), so that
    the service and the in-process loop are compared on that choice too."""
    return _calibrate(**{"actions.rate_among": 4})


@pytest.fixture(scope="module")
def particles_run():
    """With the paper's C and S, of the particles' mean and spread."""
    return _calibrate(**{"convergence.confidence": "particles"})


@pytest.fixture(scope="module")
def near_run():
    """From 3 cm: the contacts constrain every direction within a few actions, and C and S
    read the refined estimate and its information (the default)."""
    return _calibrate(0.03)


def through_the_services(setup, T_guess, T_true, recorded):
    """The messages each service would publish, handed to the next one in the order the bus
    delivers them to it."""
    estimator = EstimatorHandler(setup, T_guess, SEED)
    verifier = VerifierHandler(setup.config)
    planner = PlannerHandler(setup, "test", SEED)
    follower = RunFollower(T_true)
    commands = []
    through_the_services.candidates = {}
    through_the_services.sent = sent = {"events": {}, "commands": {}, "estimates": {}, "verdicts": {}}
    cmd = planner.start(estimator.latest)
    while cmd is not None:
        commands.append(codec.decode_command(cmd))
        through_the_services.candidates[cmd.action] = codec.cloud_fields(planner.candidates(0.0))
        follower.on("driver/command", cmd, 0.0)
        ev = recorded[cmd.action]
        events = codec.encode_events(ev, cmd.validation)  # what the driver (kinematic), then the contact service send
        status = pb.ActionStatus(action=cmd.action, state=pb.ActionStatus.DONE, reason=str(ev.outcome))
        sent["commands"][cmd.action] = cmd
        if cmd.validation:  # on contact/checks: to the planner alone
            cmd = planner.on_check(events)
            continue
        sent["events"][cmd.action] = events
        follower.on("contact/events", events, 0.0)
        estimator.on_events(events, now=0.0)
        out = dict(estimator.poll(now=0.0))
        assert set(out) == {"estimator/estimate", "estimator/tf", "estimator/particles", "estimator/contacts"}
        estimate = out["estimator/estimate"]
        verdict = verifier.on_estimate(estimate)
        sent["estimates"][cmd.action], sent["verdicts"][cmd.action] = estimate, verdict
        follower.on("estimator/estimate", estimate, 0.0)
        follower.on("verifier/verdict", verdict, 0.0)
        estimator.on_verdict(verdict)
        cmd = planner.on_action(status, estimate, verdict)
    through_the_services.result = planner.result()
    return commands, follower.records, planner.result().stop_reason


def comparable(r):
    """An ActionRecord without its wall time (a measurement, not a result)."""
    v = r.verdict
    return (r.action, r.candidate, r.outcome, r.events, r.contacts, r.sigma_scale, r.estimate.tolist(), r.ess,
            r.stages, r.translation_error_m, r.rotation_error_rad, v.iteration, v.confident, v.stable, v.consistent,
            v.consecutive, v.sigma_scale, v.terminate, v.std.tolist())


@pytest.mark.parametrize("fixture", ["run", "particles_run"])
def test_the_services_handlers_run_the_loop_as_calibrate_does(fixture, request):
    setup, T_guess, T_true, driver, records_a, result, _ = request.getfixturevalue(fixture)
    assert len(records_a) == result["actions"] >= 5 and sum(r.contacts for r in records_a) > 10
    assert len({r.sigma_scale for r in records_a}) > 1  # sigma_t was adapted along the run
    cmds_b, records_b, stop_b = through_the_services(setup, T_guess, T_true, driver.events)
    assert stop_b == result["stop_reason"]
    assert len(records_b) == len(records_a)
    for a, b in zip(driver.commands, cmds_b):
        assert a.action == b.action and np.array_equal(a.r_base, b.r_base) and np.array_equal(a.slide_base, b.slide_base)
    for a, b in zip(records_a, records_b):
        assert comparable(a) == comparable(b), a.action
    assert records_b[-1].translation_error_m < records_b[0].translation_error_m  # it did calibrate


def test_with_the_information_s_confidence_the_services_run_the_loop_as_calibrate_does(near_run):
    """The estimator refines after each update and sends the refined pose and its information's
    1-sigma; the verifier judges those, the planner acts on the refined pose, and the follower
    records it: the services give the in-process loop's commands and records."""
    from selfcal_core.quality import information_matrix

    setup, T_guess, T_true, driver, records_a, result, _ = near_run
    cmds_b, records_b, stop_b = through_the_services(setup, T_guess, T_true, driver.events)
    assert stop_b == result["stop_reason"] and len(records_b) == len(records_a)
    for a, b in zip(driver.commands, cmds_b):
        assert a.action == b.action and np.array_equal(a.r_base, b.r_base)
    for a, b in zip(records_a, records_b):
        assert comparable(a) == comparable(b), a.action
    sent = through_the_services.sent
    informed = [k for k, m in sent["estimates"].items() if m.HasField("refined")]
    assert informed  # (not before the contacts constrain every direction)
    for k in set(sent["estimates"]) - set(informed):  # there the particles' spread decides
        np.testing.assert_allclose(sent["verdicts"][k].std, np.sqrt(sent["estimates"][k].variance))
    exact = FilterModel(None, setup.model.cloud, setup.config.filter, "cpu", env=setup.env)
    for k in informed:
        est, verdict = sent["estimates"][k], sent["verdicts"][k]
        refined = codec.decode_pose(est.refined)
        np.testing.assert_array_equal(verdict.std, est.information_std)  # what C read
        assert not np.allclose(est.information_std, np.sqrt(est.variance))
        np.testing.assert_array_equal(records_b[k - 1].estimate, refined)  # what the run reports
        # the 1-sigma of the information of every contact up to k at the refined pose
        G = np.concatenate([setup.robot.fk(driver.events[j].q)[driver.events[j].contact.astype(bool)]
                            for j in range(1, k + 1)])
        info = information_matrix(exact, refined, G, setup.config.filter.sigma_p)
        np.testing.assert_allclose(est.information_std, np.sqrt(np.diag(np.linalg.pinv(info))), rtol=1e-6)


def test_the_candidates_shown_are_those_the_planner_weighed_in_process_and_as_a_service(run):
    """planner/candidates (the service) and the in-process observer's Choice agree, action by
    action: the chosen touch is the action's candidate and one of the feasible ones planned, the
    others planned are shown feasible or not, every one planned was weighed, and the first
    planned was near the top of the expected gain."""
    setup, T_guess, T_true, driver, records, _, choices = run
    through_the_services(setup, T_guess, T_true, driver.events)
    clouds = through_the_services.candidates
    assert [c.action for c in choices] == [r.action for r in records]
    for choice, rec in zip(choices, records):
        f = clouds[rec.action]
        np.testing.assert_allclose(np.stack([f[a] for a in "xyz"], axis=1), setup.candidates.r, atol=1e-6)
        assert choice.chosen == rec.candidate and np.flatnonzero(f["state"] == 3).tolist() == [rec.candidate]
        assert rec.candidate in choice.feasible and set(choice.feasible) <= set(choice.planned)
        assert sorted(np.flatnonzero(f["state"] == 2)) == sorted(set(choice.planned) - set(choice.feasible))
        assert sorted(np.flatnonzero(f["state"] == 4)) == sorted(set(choice.feasible) - {rec.candidate})
        assert np.all(f["action"] == rec.action) and np.all(choice.allowed[choice.planned])
        assert np.array_equal(f["state"] >= 1, choice.allowed)
        np.testing.assert_allclose(f["score"], choice.score, rtol=1e-6, atol=1e-6 * choice.score.max())
        # near-ties are broken by a factor in [0.8, 1]: none weighed scores over 1/0.8 of the first
        assert choice.score[choice.planned[0]] >= 0.8 * choice.score[choice.allowed].max()
    assert any(len(c.planned) > 1 for c in choices)  # some actions found infeasible candidates first
    assert any(len(c.feasible) > 1 for c in choices)  # and some weighed feasible ones by score per second


def _loose_run(driver_around=Recorded, **overrides):
    """(setup, driver, T_true, result) of a run whose loose criteria converge within a few
    actions, centimetres off, followed by two validation touches that report (check_after 0);
    `driver_around` wraps the kinematic simulator."""
    cfg = CalibrationConfig().replace(**{
        "filter.particles": 3000, "sdf.resolution": 0.004, "max_actions": 12, "validation.touches": 2,
        "validation.check_after": 0, **overrides,
        "convergence.consecutive": 2, "convergence.theta_std_trans": 0.05, "convergence.theta_std_rot": 0.1,
        "convergence.delta_e": 0.02, "convergence.window": 2, "convergence.eps_mean_trans": 0.05,
        "convergence.eps_mean_rot": 0.1, "convergence.eps_std_trans": 0.05, "convergence.eps_std_rot": 0.1})
    env = load_environment([("table", se3.IDENTITY)])
    robot = RobotModel.load(cfg.robot)
    T_true = BUILTIN_OBJECTS["table"].default_T_world_base
    T_guess = se3.compose(T_true, se3.pose_from_xyz_rpy([0.03, -0.02, 0.02, 0.02, -0.02, 0.03]))
    setup = prepare(cfg, env, robot, T_guess)
    driver = driver_around(make_driver("kinematic", DriverContext(robot, env, cfg, SEED, T_true)))
    return setup, driver, T_guess, T_true, run_calibration(setup, driver, T_guess, SEED, T_true)


def test_validation_touches_after_convergence_never_reach_the_filter():
    """Loose criteria converge within a few actions; then come validation touches: the same in
    process and through the handlers, away from the places touched, judged on the final estimate.
    The few actions leave a direction weak (which would leave the estimate unrefined, so any
    weakness passes here): the fit may wander along it, and where its pose fails touches the
    filter's estimate passes, the result keeps the filter's estimate, the refinement rejected
    (test_refine.py makes both happen; here the run decides)."""
    setup, driver, T_guess, T_true, result = _loose_run(**{"refine.enabled": True, "quality.max_weakness": 1e9})
    ref = result["refinement"]
    rejected = bool(ref["rejected"])
    assert not rejected or "predicts the validation touches" in ref["rejected"]
    assert result["validation"]["estimate"] == ("filter" if rejected else "refined")
    assert result["quality"]["refined"] != rejected
    assert (result["estimate"] == ref["filter_estimate"]) == rejected
    assert result["converged"] and result["actions"] < 12
    v = result["validation"]
    assert [c["action"] for c in v["checks"]] == [result["actions"] + 1, result["actions"] + 2]
    assert [c.validation for c in driver.commands] == [False] * result["actions"] + [True, True]
    r = np.array([c["r_world"] for c in v["checks"]])
    touched = np.array([se3.transform_points(T_true, c.r_base) for c in driver.commands[:result["actions"]]])
    # the planned places (world, under the estimate) keep validation.min_distance from the others
    assert np.linalg.norm(r[:, None] - se3.transform_points(result_estimate(result), touched)[None], axis=2).min() \
        > 0.04
    # each check's error is the first contact's distance under the final estimate; the kinematic
    # simulator touches the true surface exactly, so it is at most what the estimate's error moves
    # a point within the arm's reach (1.5 m)
    bound = result["translation_error_m"] + 1.5 * result["rotation_error_rad"] + 1e-3
    for c in v["checks"]:
        assert c["error_m"] is not None and abs(c["error_m"]) <= bound, (c, bound)
    cmds, records, stop = through_the_services(setup, T_guess, T_true, driver.events)
    res = through_the_services.result
    assert stop == "converged" and len(records) == result["actions"] and len(cmds) == len(driver.commands)
    got = codec.decode_validation(res)  # the planner's: judged at the filter's estimate
    assert [c.action for c in got.checks] == [c["action"] for c in v["checks"]]
    assert res.actions == result["actions"]
    exact = FilterModel(None, setup.model.cloud, setup.config.filter, "cpu", env=setup.env)
    fit = got.judged_at(exact, se3.pose(ref["estimate"]["xyz"], ref["estimate"]["quat_xyzw"]), "refined")
    assert max(abs(a.error - b.error) for a, b in zip(got.checks, fit.checks)) > 1e-5  # the fit moved the surface
    # the result's checks are judged at its estimate: the filter's where the fit failed touches it passed
    reported = got if rejected else fit
    np.testing.assert_allclose([c.error for c in reported.checks], [c["error_m"] for c in v["checks"]], atol=1e-9)
    assert reported.passed == v["passed"]
    assert not rejected or (got.passed and not fit.passed)


class FirstCheckEnds(Recorded):
    """The first validation touch ends without a contact, with `outcome`."""

    outcome: Outcome

    def execute(self, cmd):
        if cmd.validation and not any(c.validation for c in self.commands):
            self.commands.append(cmd)
            self.events[cmd.action] = ContactEvents(cmd.action, np.zeros((0, 7)), np.zeros(0, dtype=np.int32),
                                                    self.outcome)
            return self.events[cmd.action]
        return super().execute(cmd)


class FirstCheckAborted(FirstCheckEnds):
    """As a joint limit would end it."""

    outcome = Outcome.aborted("joint 5 at its limit (-2.877 rad)")


def test_a_validation_touch_aborted_without_contact_is_made_up_for():
    """It says nothing of the pose: it neither fails the validation nor counts as one of its
    touches, and another place is touched in its stead."""
    _, driver, _, _, result = _loose_run(FirstCheckAborted)
    v = result["validation"]
    assert [c["conclusive"] for c in v["checks"]] == [False, True, True], v["checks"]
    assert v["conclusive"] == 2 and [c.validation for c in driver.commands].count(True) == 3
    # the verdict is the two touches' alone (the loose criteria may stop centimetres off)
    off = [c for c in v["checks"][1:] if abs(c["error_m"]) > v["tolerance_m"]]
    assert v["passed"] == (not off)
    warned = [w for w in result["quality"]["warnings"] if w.startswith("validation")]
    assert warned == ([f"validation: {len(off)} of 3 touches off by more than 0.40 cm or without contact"] if off else [])


class FirstCheckMissed(FirstCheckEnds):
    """Meeting nothing where the estimate puts the table (it was moved between the calibration
    and its check); the touches after it meet the table."""

    outcome = Outcome.missed("no contact along the approach")


def test_a_failed_check_sends_the_run_back_to_its_actions_and_later_checks_decide(monkeypatch):
    """With validation.check_after, a failed check does not end the run: it goes on with actions
    (the check never reaches the filter), C, S and V count again, and the next round's checks
    end it. In process and through the handlers alike. The action after the failed check is
    planned as any other, with the poses drawn from the particles for its fallback."""
    from selfcal_core.calibrate import Planner

    drawn_given, handle = {}, Planner.handle

    def recording(self, *args, **kwargs):
        planned = handle(self, *args, **kwargs)
        drawn_given.setdefault(planned[1].action, kwargs.get("drawn"))
        return planned

    monkeypatch.setattr(Planner, "handle", recording)
    # the loose criteria stop centimetres off: a tolerance that passes such an estimate
    setup, driver, T_guess, T_true, result = _loose_run(FirstCheckMissed, **{
        "validation.check_after": 1, "validation.tolerance": 0.1, "max_actions": 20})
    v = result["validation"]
    first = next(c for c in driver.commands if c.validation).action
    assert drawn_given[first + 1] is not None and drawn_given[first + 1].shape[1:] == (7,)
    assert [(c["action"], c["outcome"]) for c in v["earlier_failed"]] == [(first, "missed: no contact along the approach")]
    assert first not in [h["action"] for h in result["history"]]  # never in the filter
    assert max(h["action"] for h in result["history"]) > first  # the run went on with actions
    assert result["converged"] and v["passed"] and all(c["action"] > first + 1 for c in v["checks"])
    assert f"validation: 1 failed checks of earlier estimates (actions {first}); the run went on after each" \
        in quality_lines(result)
    cmds, records, stop = through_the_services(setup, T_guess, T_true, driver.events)
    res = through_the_services.result
    assert stop == "converged" and [r.action for r in records] == [h["action"] for h in result["history"]]
    assert [c.action for c in codec.decode_validation(res).earlier] == [first]
    # a replay of its recording goes on past the failed check as the run did, and stops where it stopped
    sent = through_the_services.sent
    info = pb.RunInfo(config_json=json.dumps(setup.config.to_dict()), seed=SEED, object="table",
                      T_world_base_guess=codec.encode_pose(T_guess), T_world_base_true=codec.encode_pose(T_true))
    again = replay(Recording("in memory", info, sent["events"], sent["commands"], sent["estimates"], sent["verdicts"],
                             res, []))
    assert again.difference is None and again.converged and len(again.records) == result["actions"]


def result_estimate(result):
    """(7,) the estimate of a result.json dict."""
    return np.array(result["estimate"]["xyz"] + result["estimate"]["quat_xyzw"])


def test_a_verdict_that_never_comes_is_waited_for_then_done_without(run):
    """The estimator service holds an action's events for the verdict before it; past
    VERDICT_WAIT it updates with the sigma_t it has."""
    from services.estimator import VERDICT_WAIT

    setup, T_guess, _, driver, _, _, _ = run
    estimator = EstimatorHandler(setup, T_guess, SEED)
    first, second = codec.encode_events(driver.events[1]), codec.encode_events(driver.events[2])
    estimator.on_events(first, now=0.0)
    assert [t for t, _ in estimator.poll(now=0.0)][0] == "estimator/estimate"
    estimator.on_events(second, now=1.0)
    assert estimator.poll(now=1.0 + VERDICT_WAIT / 2) == []  # still waiting for action 1's verdict
    out = estimator.poll(now=1.0 + VERDICT_WAIT + 0.1)
    assert out and out[0][1].action == 2


def test_events_past_the_joint_limits_or_out_of_turn_are_dropped_and_change_nothing(run):
    """One forged event with q[0] = 3.5 rad (the Panda stops at 2.90) once collapsed the particles
    (ESS 1) and left the estimate 22 cm off for good."""
    setup, T_guess, _, driver, _, _, _ = run
    estimator = EstimatorHandler(setup, T_guess, SEED)
    before = estimator.estimator.pf.particles_numpy().copy()
    forged = codec.encode_events(driver.events[1])
    forged.events[0].q[0] = 3.5
    with pytest.raises(ValueError, match="joint 0 at 3.500 rad, outside its limits"):
        estimator.on_events(forged, now=0.0)
    assert estimator.poll(now=100.0) == [] and np.array_equal(estimator.estimator.pf.particles_numpy(), before)
    estimator.on_events(codec.encode_events(driver.events[1]), now=0.0)
    assert estimator.poll(now=0.0)[0][1].action == 1
    with pytest.raises(ValueError, match="action 1 was already taken in"):
        estimator.on_events(codec.encode_events(driver.events[1]), now=0.0)
    nan = codec.encode_events(driver.events[2])
    nan.events[0].q[3] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        estimator.on_events(nan, now=0.0)


def test_after_a_touch_the_planner_hops_from_its_start_to_a_nearby_one(run):
    """Sure of the pose, after a touch the next action on the same face nearby goes straight
    from the start the arm waits at (the via poses back along the one normal and in along the
    other); after an abort, or with mujoco.park_timeout = 0, it comes from home."""
    from selfcal_core.actions import command_start, hop_via
    from selfcal_core.calibrate import Planner

    setup, _, T_true, *_ = run
    cov = np.diag([0.002] * 3 + [0.002] * 3) ** 2
    c = setup.candidates

    def next_to(planner, first_cand, k=None):
        near = (np.linalg.norm(c.r - c.r[first_cand], axis=1) < 0.15) & (c.n @ c.n[first_cand] > 0.99)
        near[first_cand] = False
        if k is not None:  # that one alone
            near &= np.arange(len(near)) == k
        return planner.handle(T_true, cov, only=near, fallback=False)

    def after_a_touch():
        planner = Planner(setup, SEED, hops=True)
        cand, first = planner.handle(T_true, cov)
        planner.ended(Outcome.touched())
        return planner, cand, first

    # a nearby place whose hop is clear and pays (not every one's is: the way between two starts
    # passes the arm near the object)
    _, cand, _ = after_a_touch()
    hop = None
    for k in np.argsort(np.linalg.norm(c.r - c.r[cand], axis=1))[1:40]:
        planner, cand, first = after_a_touch()
        try:
            _, cmd = next_to(planner, cand, k)
        except RuntimeError:  # not on the face, too far, or not plannable
            continue
        if cmd.hop_from:
            hop, place = cmd, int(k)
            break
    assert hop is not None
    assert hop.hop_from == first.action == hop.action - 1
    tip = setup.robot.tip_ee
    np.testing.assert_allclose(hop.hop_via_base, hop_via(command_start(first, tip), first.n_base,
                                                         command_start(hop, tip), hop.n_base))
    assert 0 < hop.hop_slow_distance <= 0.1
    planner.ended(Outcome.aborted("force limit"))
    _, after_abort = next_to(planner, cand, place)
    assert after_abort.hop_from == 0 and after_abort.hop_via_base is None
    assert next_to(Planner(setup, SEED), cand, place)[1].hop_from == 0  # a driver that does not park
    planner = Planner(dataclasses.replace(setup, config=setup.config.replace(**{"mujoco.park_timeout": 0.0})), SEED,
                      hops=True)
    cand, _ = planner.handle(T_true, cov)
    planner.ended(Outcome.touched())
    assert next_to(planner, cand)[1].hop_from == 0


def test_a_service_is_dead_for_the_run_only_once_its_token_has_been_gone_the_grace():
    """The planner's Absences: a token that goes and comes back within the grace ends nothing; one
    gone for longer names its service, and the verdict stays (a later return does not undo it)."""
    a = Absences(10.0)
    a.on_alive("verifier", True, 0.0)
    a.on_alive("verifier", False, 5.0)
    assert a.dead(14.0) is None
    a.on_alive("verifier", True, 14.5)  # back after 9.5 s: a link zenoh closed and reopened
    a.on_alive("verifier", False, 20.0)
    assert a.dead(29.0) is None  # the grace counts from the last going
    a.on_alive("estimator", False, 21.0)
    assert a.dead(30.5) == "verifier"
    a.on_alive("verifier", True, 31.0)
    assert a.dead(31.0) == "verifier"
