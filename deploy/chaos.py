#!/usr/bin/env python3
"""A chaos soak of the compose cluster: faults at seeded random times, then an account of
every chunk the actors saw acknowledged against the chunks the learner trained.

Run it through deploy/chaos.sh, which builds what it needs. The faults:
  kill_actor       kill -9 of one actor (compose restarts it: restart on-failure)
  kill_learner     kill -9 of the learner (compose restarts it; it resumes with --resume)
  partition_actor  one actor off the network for 5-30 s (docker network disconnect/connect)
  pause            one container (learner or actor) paused for 3-10 s (docker pause/unpause)
  restart_all      every container restarted at once (SIGTERM, then start)
`--faults AT:KIND,...` replaces the seeded schedule with the faults given (seconds into the
soak), to replay a sequence that a soak failed on. A kill is a SIGKILL of the container's
process from the host, as a crash would be (`docker kill` counts as a manual stop, which
restart policies leave stopped). Nothing is restarted by hand: recovery is the restart
policy's and the processes' own. A killed container that is not running again within 60 s is
started by hand and counted in `hand_restarts`.

The account (DIR/chaos-report.json):
  acked_chunks      chunks the actors logged as acknowledged ("chunk acked", per actor and
                    session)
  trained_chunks    rows of the learner's ledger (ledger.jsonl: every chunk an applied update
                    trained, written before the update's checkpoint, trimmed on resume to what
                    the checkpoint holds)
  acked_not_trained acknowledged, never trained; those acknowledged by a learner process that
                    then crashed are acked_not_trained_in_learner_crashes
  learner_exits_not_injected  learner exits with a non-zero code that no kill_learner fault
                    caused (from docker-events.jsonl): crashes all the same, and --check fails
  trained_not_acked trained, but the actor never logged the ack (it was killed or cut off
                    before the ack arrived): not a loss
  trained_twice     ledger rows naming the same (actor, session, chunk) twice
  versions_strictly_increasing  the weight versions the learner published, across restarts
  eval_success      deterministic eval of the final checkpoint (100 episodes)
  faults            kind, at_s (seconds into the soak), recovered_s (to the next update)
"""

import argparse
import datetime as dt
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
KINDS = ["kill_actor", "kill_learner", "partition_actor", "pause", "restart_all"]


def sh(*args, check=True, capture=True):
    r = subprocess.run(list(args), capture_output=capture, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {r.stderr.strip()}")
    return r.stdout.strip() if capture else ""


def compose_bin():
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    return ["docker-compose"]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse_ts(s):
    s = s.rstrip("Z")
    if "." in s:
        head, frac = s.split(".", 1)
        s = f"{head}.{frac[:6]}"
    return dt.datetime.fromisoformat(s).replace(tzinfo=dt.timezone.utc).timestamp()


def json_lines(text):
    """The JSON log lines of `docker logs -t` output: (docker time, record)."""
    for line in text.splitlines():
        stamp, _, rest = line.partition(" ")
        rest = rest.strip()
        try:
            ts = parse_ts(stamp)
        except ValueError:
            continue  # a blank or wrapped line
        if not rest.startswith("{"):
            yield ts, None, rest
            continue
        try:
            yield ts, json.loads(rest), rest
        except ValueError:
            continue


class Cluster:
    def __init__(self, a, out):
        self.project = f"boxpush-chaos-{os.getpid()}"
        self.port = free_port()
        self.env = dict(
            os.environ,
            SCENARIO=a.scenario,
            ALGO=a.algo,
            STEPS=str(a.steps),
            CHECKPOINT_INTERVAL="1",
            LOG_FORMAT="json",
            LEARNER_LOG="info,boxpush_server::lifecycle=debug",
            ACTOR_LOG="info,boxpush_actor::run=debug",
            PORT=str(self.port),
            BOXPUSH_TOKEN=a.token,
        )
        self.dc = compose_bin() + ["-p", self.project, "-f", os.path.join(HERE, "docker-compose.yml"),
                                   "-f", os.path.join(HERE, "docker-compose.soak.yml")]
        self.out = out

    def run(self, *args, check=True):
        r = subprocess.run(self.dc + list(args), env=self.env, capture_output=True, text=True)
        if check and r.returncode != 0:
            raise RuntimeError(f"compose {' '.join(args)}: {r.stderr.strip()}")
        return r.stdout.strip()

    def ids(self, service):
        return [c for c in self.run("ps", "-q", service).split() if c]

    def health(self):
        ids = self.ids("learner")
        if not ids:
            return ""
        return sh("docker", "inspect", "-f", "{{.State.Health.Status}}", ids[0], check=False)

    def network(self):
        ids = self.ids("learner")
        nets = sh("docker", "inspect", "-f", "{{range $k, $v := .NetworkSettings.Networks}}{{$k}} {{end}}", ids[0])
        return nets.split()[0]


def running(cid):
    return sh("docker", "inspect", "-f", "{{.State.Running}}", cid, check=False).strip() == "true"


def kill9(cid):
    """SIGKILLs the container's process from the host, as a crash would, and waits for the
    restart policy to bring it back; starts it by hand (and says so) after 60 s."""
    pid = sh("docker", "inspect", "-f", "{{.State.Pid}}", cid, check=False).strip()
    start = time.time()
    try:
        os.kill(int(pid), signal.SIGKILL)
    except (ValueError, ProcessLookupError):
        pass  # not running: nothing to kill
    # The crash's own time: the fault's start is earlier by the compose queries before it (a
    # second or more with docker-compose v1), enough to fall before a just-restarted learner's
    # start and so to credit the killed process's last acks to the one before it.
    killed = time.time()
    # Wait for the process to be gone, then for the restart.
    while time.time() - start < 5 and running(cid) and sh(
            "docker", "inspect", "-f", "{{.State.Pid}}", cid, check=False).strip() == pid:
        time.sleep(0.1)
    while time.time() - start < 60:
        if running(cid):
            return {"restarted_s": round(time.time() - start, 2), "killed": killed}
        time.sleep(0.5)
    sh("docker", "start", cid, check=False)
    return {"hand_restart": True, "killed": killed}


def inject(c, kind, rng, log):
    """Injects one fault; returns when the fault's own action is over."""
    actors = c.ids("actor")
    learner = c.ids("learner")
    if kind == "kill_actor":
        victim = rng.choice(actors)
        return {"target": victim[:12], **kill9(victim)}
    if kind == "kill_learner":
        return {"target": "learner", **kill9(learner[0])}
    if kind == "partition_actor":
        victim = rng.choice(actors)
        net = c.network()
        secs = rng.uniform(5, 30)
        sh("docker", "network", "disconnect", net, victim, check=False)
        time.sleep(secs)
        sh("docker", "network", "connect", net, victim, check=False)
        return {"target": victim[:12], "seconds": round(secs, 1)}
    if kind == "pause":
        victim = rng.choice(actors + learner)
        secs = rng.uniform(3, 10)
        sh("docker", "pause", victim, check=False)
        time.sleep(secs)
        sh("docker", "unpause", victim, check=False)
        return {"target": "learner" if victim in learner else victim[:12], "seconds": round(secs, 1)}
    if kind == "restart_all":
        sh("docker", "restart", "-t", "20", *(learner + actors), check=False)
        return {"target": "all"}
    raise ValueError(kind)


def schedule(rng, minutes):
    """Fault times (s into the soak) and kinds: every kind once in a shuffled first round,
    then random kinds; about one fault every 30 s after a 20 s warm-up."""
    span = minutes * 60
    n = max(len(KINDS), int((span - 40) / 30))
    times = sorted(rng.uniform(20, span - 20) for _ in range(n))
    first = KINDS[:]
    rng.shuffle(first)
    kinds = first + [rng.choice(KINDS) for _ in range(n - len(first))]
    return list(zip(times, kinds))


def parse_faults(text, minutes):
    """`--faults`: AT:KIND pairs, in the order of AT, each within the soak."""
    plan = []
    for item in text.split(","):
        at, sep, kind = item.strip().partition(":")
        try:
            at = float(at)
        except ValueError:
            at = None
        if not sep or at is None or kind not in KINDS or not 0 <= at < minutes * 60:
            sys.exit(f"--faults: {item!r} is not AT:KIND with AT in [0, {minutes * 60:g}) s "
                     f"and KIND one of {', '.join(KINDS)}")
        plan.append((at, kind))
    return sorted(plan)


def main():
    # SIGTERM (an aborted soak) runs the `finally` that takes the cluster down.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, required=True)
    p.add_argument("--scenario", default="pair-large")
    p.add_argument("--algo", default="mappo")
    p.add_argument("--actors", type=int, default=3)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default=None)
    p.add_argument("--steps", type=int, default=10**12, help="the learner's step budget")
    p.add_argument("--faults", default=None, metavar="AT:KIND,...",
                   help="these faults instead of the seeded schedule, e.g. 30:kill_learner,33.6:restart_all "
                        "(AT in seconds into the soak): replays one sequence that a soak failed on")
    p.add_argument("--check", action="store_true", help="exit 1 unless the soak's invariants hold")
    p.add_argument("--min-eval", type=float, default=0.9, help="with --check: the least eval success")
    # The static binary (.ci/test, build-image.sh) or a plain release build.
    static = os.path.join(HERE, "..", "target", "x86_64-unknown-linux-gnu", "release", "boxpush")
    plain = os.path.join(HERE, "..", "target", "release", "boxpush")
    p.add_argument("--binary", default=static if os.access(static, os.X_OK) else plain)
    a = p.parse_args()
    a.token = "chaos-" + os.urandom(8).hex()
    out = os.path.abspath(a.out or f"runs/chaos-{int(time.time())}")
    os.makedirs(out, exist_ok=True)
    rng = random.Random(a.seed)
    c = Cluster(a, out)
    plan = parse_faults(a.faults, a.minutes) if a.faults else schedule(rng, a.minutes)
    faults = []
    # Every container's start, signal and exit, as the daemon saw them (which signal ended a
    # learner, and when, is what tells a crash from a graceful stop).
    events_log = open(os.path.join(out, "docker-events.jsonl"), "w")
    events = subprocess.Popen(
        ["docker", "events", "--format", "{{json .}}", "--filter",
         f"label=com.docker.compose.project={c.project}"],
        stdout=events_log, stderr=subprocess.DEVNULL)
    try:
        c.run("up", "-d", "--scale", f"actor={a.actors}")
        deadline = time.time() + 120
        while c.health() != "healthy":
            if time.time() > deadline:
                raise RuntimeError("the learner never became healthy")
            time.sleep(1)
        t0 = time.time()
        print(f"cluster up: {a.actors} actors, {a.scenario} {a.algo}; {len(plan)} faults over {a.minutes} min", flush=True)
        for at, kind in plan:
            wait = t0 + at - time.time()
            if wait > 0:
                time.sleep(wait)
            start = time.time()
            detail = inject(c, kind, rng, faults)
            faults.append({"kind": kind, "at_s": round(start - t0, 2), "wall": start,
                           "done": time.time(), **detail})
            shown = {k: v for k, v in detail.items() if k != "killed"}
            print(f"{start - t0:7.1f} s  {kind} {shown}", flush=True)
        end = t0 + a.minutes * 60
        if end > time.time():
            time.sleep(end - time.time())
        # Graceful end: actors flush, then the learner drains, trains and checkpoints.
        for cid in c.ids("actor"):
            sh("docker", "stop", "-t", "20", cid, check=False)
        for cid in c.ids("learner"):
            sh("docker", "stop", "-t", "60", cid, check=False)
        logs = {"learner": "", "actors": {}}
        for cid in c.ids("learner"):
            logs["learner"] = sh("docker", "logs", "-t", cid, check=False) + "\n" + subprocess.run(
                ["docker", "logs", "-t", cid], capture_output=True, text=True).stderr
        for cid in c.ids("actor"):
            r = subprocess.run(["docker", "logs", "-t", cid], capture_output=True, text=True)
            logs["actors"][cid[:12]] = r.stdout + "\n" + r.stderr
        with open(os.path.join(out, "learner.log"), "w") as f:
            f.write(logs["learner"])
        for k, v in logs["actors"].items():
            with open(os.path.join(out, f"actor-{k}.log"), "w") as f:
                f.write(v)
        run = os.path.join(out, "run")
        subprocess.run(["rm", "-rf", run])
        sh("docker", "cp", f"{c.ids('learner')[0]}:/runs/compose", run)
    finally:
        c.run("down", "-v", check=False)
        events.terminate()
        events.wait()
        events_log.close()
    report = account(a, out, faults, logs)
    with open(os.path.join(out, "chaos-report.json"), "w") as f:
        json.dump(report, f, indent=2)
    print(json.dumps({k: v for k, v in report.items() if k not in ("faults", "lost")}, indent=2))
    if a.check:
        problems = verdict(report, a)
        for pr in problems:
            print(f"FAILED: {pr}", file=sys.stderr)
        sys.exit(1 if problems else 0)


def account(a, out, faults, logs):
    acked = {}
    for name, text in logs["actors"].items():
        for ts, rec, _ in json_lines(text):
            f = (rec or {}).get("fields", {})
            if f.get("message") == "chunk acked":
                acked[(f["actor"], f["session"], int(f["chunk"]))] = (ts, int(f.get("steps", 0)))
    rows = []
    ledger = os.path.join(out, "run", "ledger.jsonl")
    if os.path.exists(ledger):
        with open(ledger) as f:
            rows = [json.loads(l) for l in f if l.strip()]
    trained = [(r["actor"], r["session"], int(r["chunk"])) for r in rows]
    trained_set = set(trained)
    # Learner processes: the daemon's events give each one's start and exit code (the log's
    # "listening on" lines where there are no events). One that a kill_learner fault ended is
    # a crash; one that exited non-zero otherwise (SIGKILLed after a stop's grace period, a
    # panic) is a crash too, and one the verdict fails.
    log_starts, versions, updates = [], [], []
    for ts, rec, raw in json_lines(logs["learner"]):
        if rec is None:
            if raw.startswith("listening on"):
                log_starts.append(ts)
            continue
        f = rec.get("fields", {})
        if f.get("message") == "weights published" and "version" in f:
            versions.append(int(f["version"]))
        if f.get("message") == "update done" and "update" in f:
            updates.append(ts)
    ev_starts, dies = learner_events(os.path.join(out, "docker-events.jsonl"))
    starts = ev_starts or log_starts
    kills = [f.get("killed", f["wall"]) for f in faults if f["kind"] == "kill_learner"]
    t0 = faults[0]["wall"] - faults[0]["at_s"] if faults else 0.0
    not_injected = [(t, code, sig) for t, code, sig in dies
                    if code != 0 and not any(k - 1 <= t <= k + 10 for k in kills)]
    unexpected = [{"at_s": round(t - t0, 2), "exit_code": code, "signal_before": sig}
                  for t, code, sig in not_injected]
    crashes = sorted(kills + [t for t, _, _ in not_injected])
    crash_windows = []
    for k in crashes:
        # The killed process lived from its start to the next process's start: acks logged a
        # moment after the kill (in flight when the signal landed) are still the killed
        # process's.
        begun = max([s for s in starts if s <= k], default=0.0)
        ended = min([s for s in starts if s > k], default=k + 30.0)
        crash_windows.append((begun, ended))
    lost = sorted(set(acked) - trained_set)
    in_crash, outside = [], []
    per_crash = {}
    for key in lost:
        ts = acked[key][0]
        hit = next((i for i, (b, e) in enumerate(crash_windows) if b <= ts <= e), None)
        if hit is None:
            outside.append(key)
        else:
            in_crash.append(key)
            per_crash[(hit, key[0])] = per_crash.get((hit, key[0]), 0) + 1
    outside_set = set(outside)
    lost_rows = [{"actor": k[0], "session": k[1], "chunk": k[2],
                  "acked_at_s": round(acked[k][0] - t0, 2), "in_learner_crash": k not in outside_set}
                 for k in lost]
    report_faults = []
    for f in faults:
        nxt = next((u for u in updates if u > f["done"]), None)
        report_faults.append({
            "kind": f["kind"],
            "at_s": f["at_s"],
            "recovered_s": round(nxt - f["wall"], 2) if nxt else None,
            **{k: v for k, v in f.items() if k not in ("kind", "at_s", "wall", "done", "killed")},
        })
    eval_success = None
    try:
        ev = sh(a.binary, "eval", "--checkpoint", os.path.join(out, "run"), "--episodes", "100",
                "--deterministic", "--json")
        eval_success = json.loads(ev.splitlines()[-1])["success_rate"]
    except Exception as e:  # the report still says what it could count
        print(f"eval failed: {e}", file=sys.stderr)
    return {
        "minutes": a.minutes,
        "scenario": a.scenario,
        "algo": a.algo,
        "actors": a.actors,
        "seed": a.seed,
        "faults": report_faults,
        "acked_chunks": len(acked),
        "trained_chunks": len(trained),
        "acked_not_trained": len(lost),
        # Trained, but the actor never logged the ack (killed or cut off before it arrived).
        "trained_not_acked": len(trained_set - set(acked)),
        "acked_not_trained_in_learner_crashes": len(in_crash),
        "acked_not_trained_outside_learner_crashes": len(outside),
        "lost": lost_rows,
        "learner_crashes": len(crashes),
        "learner_exits_not_injected": unexpected,
        "hand_restarts": sum(1 for f in faults if f.get("hand_restart")),
        "max_lost_per_actor_per_crash": max(per_crash.values(), default=0),
        "trained_twice": len(trained) - len(trained_set),
        "versions_strictly_increasing": all(b > a_ for a_, b in zip(versions, versions[1:])),
        "versions_published": len(versions),
        "updates": len(rows and {r["update"] for r in rows}),
        "eval_success": eval_success,
    }


def learner_events(path):
    """The learner container's starts (times) and exits (time, exit code, the last signal the
    daemon sent it before) from `docker events` JSON lines."""
    starts, dies, signal_sent = [], [], None
    try:
        lines = open(path).read().splitlines()
    except OSError:
        return [], []
    for line in lines:
        try:
            e = json.loads(line)
        except ValueError:
            continue
        attrs = e.get("Actor", {}).get("Attributes", {})
        if e.get("Type") != "container" or attrs.get("com.docker.compose.service") != "learner":
            continue
        t, action = e["timeNano"] / 1e9, e.get("Action", "")
        if action == "start":
            starts.append(t)
            signal_sent = None
        elif action == "kill":
            signal_sent = int(attrs.get("signal", 0))
        elif action == "die":
            dies.append((t, int(attrs.get("exitCode", 0)), signal_sent))
    return starts, dies


def verdict(r, a):
    problems = []
    if r["trained_twice"]:
        problems.append(f"{r['trained_twice']} chunks trained twice")
    if r["acked_not_trained_outside_learner_crashes"]:
        problems.append(f"{r['acked_not_trained_outside_learner_crashes']} acknowledged chunks lost outside learner crashes")
    if r["max_lost_per_actor_per_crash"] > 2:
        problems.append(f"a learner crash lost {r['max_lost_per_actor_per_crash']} chunks of one actor (> 2)")
    for u in r["learner_exits_not_injected"]:
        problems.append(f"the learner exited with {u['exit_code']} at {u['at_s']} s, not killed by a fault "
                        f"(the signal before it: {u['signal_before']})")
    if r["hand_restarts"]:
        problems.append(f"{r['hand_restarts']} killed containers had to be started by hand")
    if not r["versions_strictly_increasing"]:
        problems.append("weight versions did not increase strictly")
    if r["acked_chunks"] == 0 or r["trained_chunks"] == 0:
        problems.append("nothing was acknowledged or trained")
    if any(f["recovered_s"] is None for f in r["faults"]):
        problems.append("training did not resume after a fault")
    if r["eval_success"] is None or r["eval_success"] < a.min_eval:
        problems.append(f"final eval success {r['eval_success']} < {a.min_eval}")
    return problems


if __name__ == "__main__":
    main()
