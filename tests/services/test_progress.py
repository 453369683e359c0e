"""What the command line prints while the services start, and at the end of a run: the
estimate, the forces, and the notes a person should not miss (a peak near the force limit,
aborted or refused actions, false touches, lost robot samples)."""

from services.cli.progress import StartupProgress, summary_lines


def _result(**extra):
    history = [{"action": 1, "status": "touched"},
               {"action": 2, "status": "aborted: contact on the way to the start", "false_contacts": 1},
               {"action": 3, "status": "refused: contact pose unreachable along the approach"},
               {"action": 4, "status": "touched", "false_contacts": 2}]
    return {"estimate": {"xyz": [-0.75001, -0.3, 0.75], "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}, "actions": 4,
            "history": history, **extra}


def test_a_peak_within_ten_percent_of_the_limit_is_a_safety_line():
    quiet = summary_lines(_result(max_contact_force_n=12.0, max_true_contact_force_n=26.9, sim_time_s=120.0), 30.0)
    assert not any(ln.startswith("SAFETY") for ln in quiet)  # 26.9 N: 10.3% under the limit
    assert "robot time 120 s (30.0 s per action); largest contact force 12.0 N measured, 26.9 N true" in quiet[1]
    near = summary_lines(_result(max_contact_force_n=12.0, max_true_contact_force_n=27.1), 30.0)
    assert [ln for ln in near if ln.startswith("SAFETY")] == [
        "SAFETY: the peak contact force 27.1 N came within 10% of the 30 N limit"]
    measured = summary_lines(_result(max_contact_force_n=28.0), 30.0)  # a real arm: no truth
    assert any(ln.startswith("SAFETY: the peak contact force 28.0 N") for ln in measured)
    assert "true" not in measured[1]
    phases = {"transit": 48.0, "retract": 27.6, "slide": 22.0, "approach": 21.8, "tare": 0.6, "idle": 0.0}
    split = summary_lines(_result(max_contact_force_n=5.0, sim_time_s=120.0, robot_time_by_phase_s=phases), 30.0)
    assert split[1].startswith("robot time 120 s (30.0 s per action, transit 40%, retract 23%, slide 18%, "
                               "approach 18%); ")  # a share under 1% (the tare's 0.5%) is left out


def test_the_estimate_comes_first_and_aborted_refused_and_false_touches_are_named():
    lines = summary_lines(_result(false_contacts=3), 30.0)
    assert lines[0] == "estimate T_world_base xyz [-0.75, -0.3, 0.75] quat_xyzw [0.0, 0.0, 0.0, 1.0]"
    assert "note: 1 action aborted: 2 (contact on the way to the start)" in lines
    assert "note: 1 action refused: 3 (contact pose unreachable along the approach)" in lines
    assert "note: 3 contact events off the object at the true pose (not touches of it), in actions 2, 4" in lines
    clean = summary_lines({**_result(), "history": [{"action": 1, "status": "touched"}], "false_contacts": 0}, 30.0)
    assert not any(ln.startswith(("note", "SAFETY")) for ln in clean)


def test_lost_robot_samples_are_a_warning_and_none_lost_says_nothing():
    lines = summary_lines(_result(lost_samples=1548), 30.0)
    assert [ln for ln in lines if "robot samples" in ln] == [
        "WARNING: 1548 robot samples never reached the contact service; the events of their actions were made "
        "without them (see the contact service's log)"]
    assert not any("robot samples" in ln for ln in summary_lines(_result(lost_samples=0), 30.0))


def test_the_start_up_names_who_is_still_starting_and_what_it_last_logged(tmp_path):
    (tmp_path / "estimator.log").write_text("INFO selfcal: loading\nINFO selfcal_core.environment: building SDF of "
                                            "table: 160x110x90 nodes at 2.0 mm\n\n")
    said = []
    p = StartupProgress(["driver", "estimator", "planner"], str(tmp_path), said.append, t0=100.0, period=15.0)
    p.poll({"driver"}, 110.0)
    assert said == []  # not yet a period
    p.poll({"driver"}, 116.0)
    assert said == ["waiting for estimator, planner (16 s): estimator: INFO selfcal_core.environment: building SDF "
                    "of table: 160x110x90 nodes at 2.0 mm; planner: nothing logged yet"]
    p.poll({"driver", "estimator"}, 125.0)
    assert len(said) == 1  # the next line one period after the last
    p.poll({"driver", "estimator", "planner", "launch"}, 128.0)
    p.poll(set(), 200.0)  # a service that goes later is the run's business, not the start-up's
    assert said[1:] == ["all services up after 28 s"]
