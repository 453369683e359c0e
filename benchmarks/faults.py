"""Faults and forged messages against the real pipeline (six processes, Zenoh peers on loopback,
the kinematic driver, M = 3000): what CI's tests/services/test_faults.py does once, here for every
service and with a flood of forged payloads. Prints a table; results in benchmarks/RESULTS.md.

  python benchmarks/faults.py [--seed S] [--flood N] [--out DIR]

- kill -9 of each service at a random action (1-3, from --seed): how long until the launcher
  ends, its exit status, the cause result.json names, whether the recording replays, and whether
  any process is left.
- a flood of N payloads during one run (random bytes, and well-formed messages with forged or
  out-of-range values: terminating verdicts, run results, commands with NaN, events past the
  joint limits, NaN estimates) on every topic's key and on wildcards (selfcal/**,
  selfcal/RUN/driver/*), unsigned as an attacker without the run key sends them: the run must end
  as the same seed ends without them, estimate for estimate, with no command the planner did not
  send executed.

Every address is 127.0.0.1; each run is bounded in time, and the flood in count."""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from services.cli.launch import free_port  # noqa: E402
from services.wire import codec, topics  # noqa: E402
from services.wire.mcap import read_recording  # noqa: E402
from services.wire.proto import selfcal_v1_pb2 as pb  # noqa: E402

RUN = ["--object", "table", "--particles", "3000", "--set", "sdf.resolution=0.004", "--max-actions", "6"]
SERVICES = ("recorder", "driver", "contact", "estimator", "verifier", "planner")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except (ProcessLookupError, FileNotFoundError):
        return False


def launch(out: str, seed: int, listen: str | None = None, extra: tuple = ()) -> subprocess.Popen:
    extra = (["--listen", listen] if listen else []) + list(extra)
    return subprocess.Popen([sys.executable, "-m", "services.cli", "launch", *RUN, "--seed", str(seed), "--out", out,
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def follow(p: subprocess.Popen, until_action: int | None, timeout: float = 600):
    """Read the launcher's lines (until action `until_action` is printed, or the end); its pids."""
    lines, pids, t_end = [], {}, time.monotonic() + timeout
    while time.monotonic() < t_end:
        line = p.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("started"):
            pids = {n: int(pid) for n, pid in re.findall(r"(\w+) \(pid (\d+)\)", line)}
        m = re.match(r"action\s+(\d+) ", line)
        if until_action is not None and m and int(m.group(1)) >= until_action:
            break
    return lines, pids


def replays(path: str) -> str:
    """'yes' when selfcal replay reads the recording and re-estimates it, else why not."""
    try:
        rec = read_recording(path)
    except ValueError as exc:
        return f"no: {exc}"
    p = subprocess.run([sys.executable, "-m", "services.cli", "replay", path, "--quiet", "--out",
                        os.path.join(os.path.dirname(path), "replay")], capture_output=True, text=True, timeout=600)
    lost = f" ({'; '.join(rec.notes)})" if rec.notes else ""
    return ("yes" if p.returncode == 0 else f"differs (exit {p.returncode})") + lost


def kill_run(service: str, at: int, seed: int, root: str) -> dict:
    out = os.path.join(root, f"kill-{service}")
    p = launch(out, seed)
    lines, pids = follow(p, at)
    os.kill(pids[service], signal.SIGKILL)
    t0 = time.monotonic()
    try:
        p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
    ended_s = time.monotonic() - t0
    time.sleep(1.0)
    res_path = os.path.join(out, "result.json")
    result = json.load(open(res_path)) if os.path.isfile(res_path) else {}
    return {"service": service, "killed_at_action": at, "ended_s": round(ended_s, 1), "exit": p.returncode,
            "stop_reason": result.get("stop_reason", "no result.json"), "actions": result.get("actions"),
            "replays": replays(os.path.join(out, "run.mcap")),
            "left": [n for n, pid in pids.items() if alive(pid)]}


def forged_payloads(n: int, run_id: str, rng: random.Random):
    """n (key, payload) pairs: random bytes and well-formed lies, on every topic and on wildcards."""
    keys = [topics.key(run_id, t) for t in topics.TOPICS] + [f"selfcal/{run_id}/**", "selfcal/**",
                                                             f"selfcal/{run_id}/driver/*", f"selfcal/*/driver/command"]
    nan = float("nan")
    lies = [pb.Verdict(action=a, terminate=True, sigma_scale=1.0, std=[0.0] * 6) for a in range(1, 10)]
    lies += [pb.RunResult(run_id=run_id, converged=True, stop_reason="injected", actions=3),
             pb.SlideCommand(action=99, r_base=[nan, 0, 0], n_base=[0, 0, 1], slide_base=[1, 0, 0],
                             quat_base_ee=[0, 0, 0, 1], standoff=0.1, overshoot=0.1, max_slide=0.05,
                             event_spacing=1e-300),
             pb.Estimate(action=2, T_world_base=codec.encode_pose([nan] * 7), covariance=[1e308] * 36)]
    lies += [pb.ContactEvents(action=a, status="touched", events=[pb.ContactEvents.Event(q=[3.5] * 7, contact=True)])
             for a in range(1, 7)]
    lies += [pb.ActionStatus(action=a, state=pb.ActionStatus.DONE, reason="touched", samples=60) for a in range(1, 7)]
    for _ in range(n):
        key = rng.choice(keys)
        if rng.random() < 0.5:
            yield key, bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64)))
        else:
            yield key, rng.choice(lies).SerializeToString()


def secured(root: str) -> tuple[str, list[str], subprocess.Popen]:
    """deploy/secure with fresh certificates and credentials in root, and its router on a free
    loopback port: (endpoint, the launch flags of a client of it, the router's process)."""
    import shutil

    d = os.path.join(root, "secure")
    shutil.copytree(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "deploy", "secure"), d)
    subprocess.run(["bash", os.path.join(d, "make-certs.sh"), os.path.join(d, "certs"), "localhost", "127.0.0.1"],
                   check=True, capture_output=True)
    creds = os.path.join(d, "credentials.txt")
    with open(os.open(creds, os.O_WRONLY | os.O_CREAT, 0o600), "w") as f:
        f.writelines(f"{u}:pw-{u}-{i}\n" for i, u in enumerate(("launch", *SERVICES)))
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--zenoh-config",
                               os.path.join(d, "router.json5"), "--listen", endpoint], stdout=subprocess.DEVNULL,
                              stderr=subprocess.STDOUT)
    time.sleep(1.0)
    return endpoint, ["--connect", endpoint, "--zenoh-config", os.path.join(d, "client.json5"),
                      "--zenoh-credentials", creds], router


def flood_run(n: int, seed: int, root: str, secure: bool = False) -> dict:
    """secure: through the secured router, the flood from an authenticated insider (the
    estimator's identity) that lacks only the run key."""
    import zenoh

    from services.wire.session import zenoh_config

    tag = "-secured" if secure else ""
    clean_out, flood_out = os.path.join(root, "clean" + tag), os.path.join(root, "flood" + tag)
    router = None
    if secure:
        endpoint, flags, router = secured(root)
        p = launch(clean_out, seed, extra=(*flags, "--run-id", "clean" + tag))
        conf_args = argparse.Namespace(mode="client", connect=[endpoint], listen=None, multicast_scouting=False,
                                       zenoh_config=flags[3], zenoh_credentials=flags[5])
    else:
        p = launch(clean_out, seed)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        conf_args = argparse.Namespace(mode=None, connect=[endpoint], listen=None, multicast_scouting=False,
                                       zenoh_config=None, zenoh_credentials=None)
    p.communicate(timeout=900)
    clean = json.load(open(os.path.join(clean_out, "result.json")))
    if secure:
        p = launch(flood_out, seed, extra=(*flags, "--run-id", "flood" + tag, "--run-key",
                                           os.path.join(root, "flood.key")))
    else:
        p = launch(flood_out, seed, listen=endpoint)
    lines, pids = follow(p, 1)
    session = zenoh.open(zenoh_config(conf_args, "estimator" if secure else None))
    run_id = os.path.basename(flood_out)
    sent, t0 = 0, time.monotonic()
    try:
        for key, payload in forged_payloads(n, run_id, random.Random(seed)):
            if p.poll() is not None:
                break
            session.put(key, payload)
            sent += 1
            if sent % 100 == 0:
                time.sleep(0.05)  # spread over the run's actions
    finally:
        session.close()
    p.communicate(timeout=900)
    if router is not None:
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=30)
    flooded = json.load(open(os.path.join(flood_out, "result.json")))
    same = [h["translation_error_m"] for h in clean["history"]] == [h["translation_error_m"] for h in flooded["history"]]
    rec = read_recording(os.path.join(flood_out, "run.mcap"))
    done = [m for t, _, m in rec.messages if t == "driver/status" and pb.ActionStatus.FromString(m).state in (
        pb.ActionStatus.DONE, pb.ActionStatus.REFUSED)]
    logs = "".join(open(os.path.join(flood_out, "logs", f"{s}.log")).read() for s in SERVICES)
    return {"via": "secured router, as the estimator" if secure else "peers", "sent": sent, "seconds": round(time.monotonic() - t0, 1), "exit": p.returncode,
            "stop_reason": flooded["stop_reason"], "actions": flooded["actions"],
            "clean_actions": clean["actions"], "same_estimates": same and flooded["estimate"] == clean["estimate"],
            "driver_actions": len(done), "commands_recorded": len(rec.commands),
            "tracebacks": logs.count("Traceback"), "left": [n for n, pid in pids.items() if alive(pid)]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--flood", type=int, default=10000, help="forged payloads in the flood run")
    ap.add_argument("--out", default=None, help="where the runs go (default: a temporary folder)")
    args = ap.parse_args()
    root = args.out or tempfile.mkdtemp(prefix="selfcal-faults-")
    rng = np.random.default_rng(args.seed)
    rows = [kill_run(s, int(rng.integers(1, 4)), args.seed, root) for s in SERVICES]
    print("| kill -9 of | at action | ended after (s) | exit | result.json stop_reason | actions | replays | "
          "processes left |")
    print("|---|--:|--:|--:|---|--:|---|---|")
    for r in rows:
        print(f"| {r['service']} | {r['killed_at_action']} | {r['ended_s']} | {r['exit']} | {r['stop_reason']} | "
              f"{r['actions']} | {r['replays']} | {', '.join(r['left']) or 'none'} |")
    floods = [flood_run(args.flood, args.seed, root), flood_run(args.flood, args.seed, root, secure=True)]
    print()
    print("| flood through | forged payloads | over (s) | exit | stop_reason | actions (clean run) | "
          "estimates as the clean run's | actions the driver ran / commands | tracebacks | processes left |")
    print("|---|--:|--:|--:|---|---|---|---|--:|---|")
    for f in floods:
        print(f"| {f['via']} | {f['sent']} | {f['seconds']} | {f['exit']} | {f['stop_reason']} | {f['actions']} "
              f"({f['clean_actions']}) | {'yes' if f['same_estimates'] else 'NO'} | {f['driver_actions']} / "
              f"{f['commands_recorded']} | {f['tracebacks']} | {', '.join(f['left']) or 'none'} |")
    print(f"\nruns in {root}")
    ok = all(r["ended_s"] < 30 and r["stop_reason"] != "no result.json" and not r["left"] for r in rows)
    return 0 if ok and all(f["same_estimates"] and not f["left"] and f["tracebacks"] == 0 for f in floods) else 1


if __name__ == "__main__":
    sys.exit(main())
