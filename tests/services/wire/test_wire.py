"""The wire format: generated code up to date, codec round trips, topics, the contact stream
made from wire messages equal to the detector fed in process, and the MCAP log."""

import dataclasses
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from selfcal_core import se3

from selfcal_core.config import ContactConfig
from selfcal_core.contact import ContactDetector, ContactStream
from selfcal_core.types import ContactEvents, Outcome, RobotState, SlideCommand, Verdict, quantize_state
from services.wire import codec, topics
from services.wire.mcap import McapLog
from services.wire.proto import selfcal_v1_pb2 as pb


def test_generated_code_matches_the_proto(tmp_path):
    pytest.importorskip("grpc_tools")
    from services.wire.proto.generate import protoc

    protoc(f"--descriptor_set_out={tmp_path / 'fds.bin'}")
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    from google.protobuf.descriptor_pb2 import FileDescriptorProto

    fresh = FileDescriptorSet.FromString((tmp_path / "fds.bin").read_bytes()).file[0]
    checked_in = FileDescriptorProto.FromString(pb.DESCRIPTOR.serialized_pb)

    def strip_json_names(messages):  # the descriptor set has them, generated code leaves them out
        for m in messages:
            for f in m.field:
                f.ClearField("json_name")
            strip_json_names(m.nested_type)

    strip_json_names(fresh.message_type)
    assert fresh == checked_in, "services/wire/proto/selfcal_v1_pb2.py is stale: run python -m services.wire.proto.generate"


def test_codec_round_trips():
    rng = np.random.default_rng(0)
    cmd = SlideCommand(3, rng.normal(size=3), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]),
                       np.array([0, 0, 0, 1.0]), 0.12, 0.2, 0.08, 0.01, rng.normal(size=7), 0.37,
                       np.stack([se3.pose_from_xyz_rpy(rng.normal(size=6)) for _ in range(2)]),
                       0.05 * rng.normal(size=3))
    back = codec.decode_command(pb.SlideCommand.FromString(codec.encode_command(cmd, 17).SerializeToString()))
    for f in ("r_base", "n_base", "slide_base", "quat_base_ee", "q_start", "via_base", "lead_ee"):
        assert np.array_equal(getattr(back, f), getattr(cmd, f))
    assert (back.action, back.standoff, back.max_slide, back.slow_distance) == (3, 0.12, 0.08, 0.37)
    assert (back.hop_from, back.hop_via_base) == (0, None)
    assert back.slow_slide == 0.0
    hop = dataclasses.replace(cmd, hop_from=2, hop_via_base=cmd.via_base[::-1], hop_slow_distance=0.21,
                              slow_slide=0.03)
    back = codec.decode_command(pb.SlideCommand.FromString(codec.encode_command(hop).SerializeToString()))
    assert (back.hop_from, back.hop_slow_distance) == (2, 0.21) and np.array_equal(back.hop_via_base, hop.hop_via_base)
    assert back.slow_slide == 0.03
    plain = codec.decode_command(pb.SlideCommand.FromString(codec.encode_command(
        dataclasses.replace(cmd, via_base=None, lead_ee=None)).SerializeToString()))
    assert plain.via_base is None and plain.lead_ee is None  # the defaults: behind the start, the tip
    bad = codec.encode_command(cmd)
    del bad.via_base[-1]
    with pytest.raises(ValueError, match="via_base has 13 numbers"):
        codec.decode_command(bad)
    ev = ContactEvents(4, rng.normal(size=(5, 7)), np.array([1, 1, 0, 1, 0], dtype=np.int32), Outcome.touched())
    ev2 = codec.decode_events(pb.ContactEvents.FromString(codec.encode_events(ev).SerializeToString()), 7)
    assert np.array_equal(ev2.q, ev.q) and np.array_equal(ev2.contact, ev.contact) and str(ev2.outcome) == "touched"
    v = Verdict(5, True, False, True, 2, 0.49, False, rng.normal(size=6))
    v2 = codec.decode_verdict(pb.Verdict.FromString(codec.encode_verdict(5, v).SerializeToString()))
    assert v2.consecutive == 2 and np.array_equal(v2.std, v.std) and not v2.stable
    # an estimate, with the poses drawn from its particles for the planner's fallback
    from selfcal_core.calibrate import Update
    from selfcal_core.config import CalibrationConfig
    from selfcal_core.particle_filter import StepResult

    drawn = np.stack([se3.pose_from_xyz_rpy(rng.normal(size=6)) for _ in range(3)])
    u = Update(6, StepResult(drawn[0], np.diag(rng.uniform(size=6)), 812.5, 0.0, 2), rng.normal(size=4),
               np.array([1, 0, 1, 1], dtype=np.int32), 1.5, 0.25, drawn)
    cfg = CalibrationConfig()
    msg = pb.Estimate.FromString(codec.encode_update(u, cfg).SerializeToString())
    u2 = codec.decode_update(msg, cfg)
    assert np.array_equal(u2.drawn, drawn) and np.array_equal(u2.result.covariance, u.result.covariance)
    assert (u2.action, u2.result.ess, u2.result.stages, u2.sigma_scale) == (6, 812.5, 2, 1.5)
    msg.drawn[1].qw = 2.0
    with pytest.raises(ValueError, match=r"Estimate.drawn\[1\] .*expected a finite pose with a unit quaternion"):
        codec.decode_update(msg, cfg)
    assert u2.refined is None and u2.information_std is None  # (the particles' C: none sent)
    # with convergence.confidence = "information": the refined estimate and its information's 1-sigma
    std = rng.uniform(1e-3, 1e-2, size=6)
    informed = codec.encode_update(dataclasses.replace(u, refined=drawn[2], information_std=std), cfg)
    u3 = codec.decode_update(pb.Estimate.FromString(informed.SerializeToString()), cfg)
    assert np.array_equal(u3.refined, drawn[2]) and np.array_equal(u3.information_std, std)
    assert np.array_equal(u3.best, drawn[2]) and np.array_equal(u2.best, drawn[0])
    del informed.information_std[-1]
    with pytest.raises(ValueError, match="Estimate.information_std: expected 6 values, got 5"):
        codec.decode_update(informed, cfg)
    informed.ClearField("refined")
    with pytest.raises(ValueError, match="information_std without Estimate.refined"):
        codec.decode_update(informed, cfg)


def test_an_actions_end_carries_the_drivers_stats_and_gives_them_back():
    stats = {"max_contact_force_n": 7.25, "max_true_contact_force_n": 16.5, "sim_time_s": 55.0,
             "robot_time_by_phase_s": {"transit": 31.1, "approach": 12.8, "slide": 1.4, "retract": 9.4, "tare": 0.3}}
    done = pb.ActionStatus.FromString(codec.action_end(3, Outcome.touched(), 55000, stats).SerializeToString())
    assert (done.action, done.state, done.reason, done.samples) == (3, pb.ActionStatus.DONE, "touched", 55000)
    assert codec.action_stats(done) == stats
    refused = codec.action_end(4, Outcome.refused("start pose unreachable"), 0, {})
    assert refused.state == pb.ActionStatus.REFUSED and codec.action_stats(refused)["robot_time_by_phase_s"] == {}


@pytest.mark.parametrize("t", [0.0, 0.001, 2.9999999999, 1234.5678901])
def test_stamps_never_lose_a_second(t):
    m = codec.frame_transform(np.array([0, 0, 0, 0, 0, 0, 1.0]), t)
    assert abs(m.timestamp.seconds + 1e-9 * m.timestamp.nanos - t) < 1e-9


def test_decoding_refuses_bad_messages_with_the_field_named():
    with pytest.raises(ValueError, match="SlideCommand.n_base"):
        codec.decode_command(pb.SlideCommand(r_base=[0, 0, 0], n_base=[0, 0, 2], slide_base=[1, 0, 0],
                                             quat_base_ee=[0, 0, 0, 1], standoff=0.1, overshoot=0.1,
                                             max_slide=0.1, event_spacing=0.01))
    one = codec.encode_states([RobotState(0.0, np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(6))], 0, 1, "slide")
    del one.q[-1]
    with pytest.raises(ValueError, match=r"RobotStateBatch.q: expected 7 x 1 values, got 6"):
        codec.decode_states(one, 7)
    with pytest.raises(ValueError, match="RobotStateBatch.count 0"):
        codec.decode_states(pb.RobotStateBatch(), 7)


def test_robot_state_batches_carry_the_quantized_samples_bit_for_bit_in_about_20_bytes():
    """A 1 kHz stream of a moving, noisy arm (the MuJoCo driver's noise levels): decoded, each
    sample is exactly quantize_state's; the batches compress to a fraction of the float64 form."""
    import zstandard

    rng = np.random.default_rng(0)
    t = 12.3456789 + 1e-3 * np.arange(2000)
    w = np.arange(1, 8) * 0.2
    q = 0.3 * np.sin(np.outer(t, w)) + rng.normal(scale=1e-5, size=(2000, 7))
    dq = 0.3 * w * np.cos(np.outer(t, w))
    samples = [quantize_state(RobotState(t[i], q[i], dq[i], rng.normal(scale=0.05, size=7) + 10.0,
                                         rng.normal(scale=0.3, size=6) + 5.0)) for i in range(2000)]
    got, wire = [], []
    for k in range(0, 2000, 50):
        m = codec.encode_states(samples[k:k + 50], 7 + k, 3, "slide")
        wire.append(m.SerializeToString())
        back = pb.RobotStateBatch.FromString(wire[-1])
        assert (back.seq, back.count, back.action, back.phase) == (7 + k, 50, 3, "slide")
        got += codec.decode_states(back, 7)
    for a, b in zip(samples, got):
        assert a.stamp == b.stamp and all(np.array_equal(getattr(a, f), getattr(b, f))
                                          for f in ("q", "dq", "tau", "wrench_ee"))
    # the quantization is far below the noise: at most half a quantum off the float64 sample
    assert np.abs(np.array([s.q for s in samples]) - q).max() <= 0.5e-6 + 1e-12
    per_sample = len(zstandard.ZstdCompressor().compress(b"".join(wire))) / 2000
    assert per_sample < 28, per_sample  # float64 protobuf samples: ~250 B, ~215 B after zstd


def test_topic_keys_carry_the_run_id():
    assert topics.key("r1", "driver/command") == "selfcal/r1/driver/command"
    assert topics.topic_of_key("r1", "selfcal/r1/robot/state").message is pb.RobotStateBatch
    assert topics.topic_of_key("r2", "selfcal/r1/robot/state") is None
    with pytest.raises(ValueError, match="run id"):
        topics.key("a/b", "driver/command")
    # what an observation is made of is never dropped; only what viewers draw may be
    assert {n for n, t in topics.TOPICS.items() if not t.reliable} == {
        "estimator/tf", "estimator/particles", "estimator/contacts", "robot/links", "planner/plan",
        "planner/candidates"}


def test_recorded_channels_are_the_same_in_every_run_and_old_names_still_read(tmp_path):
    from mcap.reader import make_reader

    channels = []
    for run_id in ("monday", "tuesday"):
        path = tmp_path / f"{run_id}.mcap"
        log = McapLog(str(path))
        log.write(topics.TOPICS["run/info"], pb.RunInfo(run_id=run_id, config_json="{}").SerializeToString(), 1)
        log.write(topics.TOPICS["estimator/tf"], codec.frame_transform(np.array([0, 0, 0, 0, 0, 0, 1.0]), 0.0).SerializeToString(), 2)
        log.close()
        with open(path, "rb") as f:
            r = make_reader(f)
            channels.append(sorted(c.topic for c in r.get_summary().channels.values()))
            assert [m.metadata["run_id"] for m in r.iter_metadata()] == [run_id]
    assert channels[0] == channels[1] == ["/selfcal/estimator/tf", "/selfcal/run/info"]
    assert topics.recorded_topic("selfcal/r1/estimator/tf") is topics.TOPICS["estimator/tf"]  # a key, as of old
    assert topics.recorded_topic("/selfcal/estimator/tf") is topics.TOPICS["estimator/tf"]
    assert topics.recorded_topic("/tf") is None and topics.recorded_topic("/selfcal/nope") is None


def test_contact_stream_over_the_wire_equals_the_detector_in_process(robot):
    """A touch whose force hovers at the threshold (where the debounce decides), sent through
    the codec with its stamps rounded to 1 ns: the events must be the ones the driver's own
    detector makes."""
    rng = np.random.default_rng(3)
    cfg = ContactConfig()
    K, q0 = 3000, robot.q_neutral
    det, stream = ContactDetector(robot, cfg), ContactStream(robot, cfg)
    det.begin(1, 0.01)
    phases = [(0, "tare"), (200, "approach"), (1200, "slide"), (2600, "retract")]
    R, _ = robot.fk_rotation_translation(q0)
    weight = det.mass * (R.T @ det.g_base)
    out = None
    t = 0.0
    for k in range(K):
        phase = [p for start, p in phases if k >= start][-1]
        if phase != det.phase:
            det.set_phase(phase)
        q = q0 + np.array([1e-4 * max(0, k - 1200), 0, 0, 0, 0, 0, 0])  # the hand sweeps along the slide
        f = np.zeros(3)
        if k >= 1000:
            f[2] = cfg.on_threshold + rng.normal(scale=1.0)  # at the threshold: flickers
        wrench = np.concatenate([f + weight, np.zeros(3)])
        t += 0.001
        s = quantize_state(RobotState(t, q, np.zeros(7), np.zeros(7), wrench))  # as the driver samples it
        if phase != "retract":
            det.update(s)
        batch = codec.encode_states([s], k, 1, phase).SerializeToString()
        wire, = codec.decode_states(pb.RobotStateBatch.FromString(batch), 7)
        assert stream.state(1, phase, 0.01, wire) is None
    expected = det.finish(Outcome.touched())
    out = stream.done(1, Outcome.touched(), K)
    assert out is not None and expected.count > 2
    assert np.array_equal(out.contact, expected.contact) and np.array_equal(out.q, expected.q)


def test_contact_stream_waits_for_late_samples_and_flushes(robot):
    stream = ContactStream(robot, ContactConfig())
    s = RobotState(0.001, robot.q_neutral, np.zeros(7), np.zeros(7), np.zeros(6))
    assert stream.state(1, "tare", 0.01, s) is None
    assert stream.done(1, "missed", 3) is None and stream.pending() == (1, 1, 3)  # two still on the way
    assert stream.state(1, "tare", 0.01, s) is None
    ev = stream.flush(1)
    assert ev is not None and str(ev.outcome) == "missed" and stream.pending() is None
    assert stream.state(1, "retract", 0.01, s) is None  # later samples of a finished action are ignored


def test_mcap_log_is_readable_with_crcs_and_after_a_kill(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "run.mcap"
    log = McapLog(str(path))
    state = topics.TOPICS["robot/state"]
    payloads = [pb.RobotStateBatch(seq=i, q=[i] * 7).SerializeToString() for i in range(50)]
    for i, p in enumerate(payloads):
        log.write(state, p, 1000 + i)
    log.write(topics.TOPICS["run/info"], pb.RunInfo(run_id="r1", config_json="{}", seed=3).SerializeToString(), 2000)
    log.close()
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        got = [m.data for _, ch, m in r.iter_messages(topics=["/selfcal/robot/state"])]
        schemas = {sch.name for sch, _, _ in r.iter_messages()}
        assert [m.name for m in r.iter_metadata()] == ["run_info"]
        assert [a.name for a in r.iter_attachments()] == ["config.json"]
    assert got == payloads  # the exact bytes
    assert schemas == {"selfcal.v1.RobotStateBatch", "selfcal.v1.RunInfo"}

    # a recorder killed mid-run: the chunks it completed can still be read
    code = (f"import sys; sys.path.insert(0, {os.getcwd()!r}); import os\n"
            f"from services.wire.mcap import McapLog; from services.wire import topics\n"
            f"log = McapLog({str(tmp_path / 'killed.mcap')!r})\n"
            f"for i in range(20000): log.write(topics.TOPICS['robot/state'], bytes(os.urandom(200)), i)\n"
            f"os._exit(9)\n")
    subprocess.run([sys.executable, "-c", code], check=False, timeout=120)
    from mcap.stream_reader import StreamReader
    from mcap.records import Message

    n = 0
    with open(tmp_path / "killed.mcap", "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                n += isinstance(rec, Message)
        except Exception:  # the torn last chunk
            pass
    assert 10000 < n <= 20000


@pytest.fixture(scope="module")
def robot():
    from selfcal_core.config import CalibrationConfig
    from selfcal_core.robot import RobotModel

    return RobotModel.load(CalibrationConfig().robot)


def test_a_service_drops_a_malformed_message_and_keeps_serving(tmp_path):
    """The verifier as its own process: garbage on its input is logged and dropped, and the next
    good Estimate still gets its Verdict."""
    import zenoh

    from selfcal_core import se3
    from selfcal_core.config import CalibrationConfig
    from services.cli.launch import free_port
    from services.wire.runspec import RunSpec

    spec = RunSpec("bad-input", "table", 1, "kinematic", tuple(se3.IDENTITY), tuple(se3.IDENTITY),
                   CalibrationConfig().to_dict(), str(tmp_path))
    spec.save(tmp_path / "spec.json")
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    log = open(tmp_path / "verifier.log", "w+")
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "service", "verifier", "--spec",
                          str(tmp_path / "spec.json"), "--connect", f"tcp/127.0.0.1:{port}"], stdout=log,
                         stderr=subprocess.STDOUT)
    try:
        verdicts = []
        session.declare_subscriber(topics.key("bad-input", "verifier/verdict"),
                                   lambda s: verdicts.append(pb.Verdict.FromString(s.payload.to_bytes())))
        alive = topics.alive_key("bad-input", "verifier")
        t_end = time.monotonic() + 60
        while not list(session.liveliness().get(alive, timeout=1.0)) and time.monotonic() < t_end:
            time.sleep(0.2)
        key = topics.key("bad-input", "estimator/estimate")
        for _ in range(50):  # a flood of garbage is logged once, not fifty times
            session.put(key, b"\xff\xff\xff not protobuf")
        nan_pose = pb.Estimate(action=1, T_world_base=codec.encode_pose([float("nan")] * 7),
                               covariance=np.eye(6).ravel(), ess=1.0, stages=1)
        session.put(key, nan_pose.SerializeToString())  # well formed, but no pose: dropped too
        good = pb.Estimate(action=1, T_world_base=codec.encode_pose(se3.IDENTITY), covariance=np.eye(6).ravel() * 1e-6,
                           ess=100.0, stages=1, consistency_distance=[0.0], consistency_contact=[True])
        session.put(key, good.SerializeToString())
        t_end = time.monotonic() + 20
        while not verdicts and time.monotonic() < t_end:
            time.sleep(0.1)
        assert [v.action for v in verdicts] == [1]
        assert p.poll() is None  # still running
        log.seek(0)
        text = log.read()
        assert text.count("dropped Estimate on") == 2 and "malformed" in text, text
        assert "expected a finite pose" in text and "Traceback" not in text, text
    finally:
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=20) == 0
        log.close()
        session.close()


def test_a_recording_with_garbage_or_cut_short_is_read_up_to_what_is_whole(tmp_path):
    """Bytes that crossed the bus but are no message are skipped and counted; a file whose writer
    died mid-chunk is read up to its last complete chunk, and the reader says so."""
    from services.wire.mcap import FLUSH_PERIOD, read_recording

    path = tmp_path / "run.mcap"
    log = McapLog(str(path))
    info = pb.RunInfo(run_id="r1", config_json="{}", seed=3, object="table")
    log.write(topics.TOPICS["run/info"], info.SerializeToString(), 1)
    events = topics.TOPICS["contact/events"]
    for k in range(1, 41):
        log.write(events, pb.ContactEvents(action=k, status="touched").SerializeToString(), 10 + k)
        if k == 20:
            log.write(events, b"\xff\xfe garbage", 31)
            log._flushed -= 2 * FLUSH_PERIOD  # the next write closes the chunk, as a second later would
        if k == 21:
            first_chunk_end = os.path.getsize(path)  # on disk: what a kill from here on leaves
    log.close()
    rec = read_recording(str(path))
    assert sorted(rec.events) == list(range(1, 41)) and rec.info.seed == 3
    assert rec.notes == ["skipped messages that do not decode: 1 on contact/events"]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: first_chunk_end + 10])  # killed while writing the second chunk
    rec = read_recording(str(cut))
    assert sorted(rec.events) == list(range(1, 22)) and rec.info.seed == 3
    assert any("breaks off inside a record" in n for n in rec.notes), rec.notes
