#!/usr/bin/env python3
"""Act like boxpush's `Policy.Act` with an exported policy (`boxpush export`).

    python act_onnx.py --model DIR_OR_FILE --obs-json FILE [--with-dist]
    python act_onnx.py --model DIR_OR_FILE --episode FILE_OR_-  [--with-dist]

`--obs-json` reads the file `boxpush act --obs-json` reads ({"obs": ...} for one env or a
list of envs, or a flat list of floats) and prints the JSON line `boxpush act --deterministic`
prints: the same keys, actions one row per robot, and each env's box assignment for a
hierarchical policy. Like `boxpush act`, which sends no plan, every env is decided afresh.

`--episode` reads one such observation per line (the same envs every line, one step apart,
"-" for standard input) and carries each env's plan (assignment, age, deliveries) from step
to step as a policy server does for a client that sends its plans back; it prints one line
per step, with the plans under "plans". It flushes every line, so a simulator can drive it
through a pipe.

Needs numpy, onnxruntime and scipy. The high level follows policy.json: its decision schedule
and the assignment it documents, on the same integer weights computed in float32 in the order
the Rust code computes them. Each assignment is solved by a port of the server's Kuhn-Munkres
solver, so that ties between optimal assignments break as the server breaks them, and checked
against scipy.optimize.linear_sum_assignment, which finds the same optimum but may pick
another of the tied assignments.
"""

import argparse
import json
import pathlib
import sys

import numpy as np
import onnxruntime as ort
from scipy.optimize import linear_sum_assignment

F = np.float32
IDLE_COST = F(100.0)
FORBIDDEN_COST = F(1.0e5)
MASKED_SCORE = F(-1.0e4)
MAX_LARGE = 10


def dist(a, b):
    dx, dy = F(a[0] - b[0]), F(a[1] - b[1])
    return F(np.sqrt(F(F(dx * dx) + F(dy * dy))))


class Box:
    __slots__ = ("pos", "goal", "large")

    def __init__(self, pos, goal, large):
        self.pos, self.goal, self.large = pos, goal, large


class View:
    """What the team sees of one env (Hierarchy::view)."""

    def __init__(self, spec, raw):
        v = spec["view"]
        half = np.array(v["arena_half"], dtype=F)
        p = v["self_pos_offset"]
        self.robots = raw[:, p:p + 2] * half
        k, w, o = v["boxes"], v["box_width"], v["box_offset"]
        tokens = raw[:, o:o + k * w].reshape(raw.shape[0], k, w)
        self.boxes = [None] * k
        self.delivered = 0
        for b in range(k):
            for i in range(raw.shape[0]):
                t = tokens[i, b]
                if t[12] > 0.5:
                    self.delivered |= 1 << b
                if t[13] > 0.5 and self.boxes[b] is None:
                    pos = self.robots[i] + t[0:2]
                    self.boxes[b] = Box(pos, pos + t[4:6], bool(t[10] > 0.5))
            if self.delivered & (1 << b):
                self.boxes[b] = None
        self.episode_start = bool(raw[0, v["self_time_offset"]] >= F(0.9999))


class Plan:
    def __init__(self):
        self.assignment, self.age, self.delivered = [], 0, 0

    def to_json(self):
        return {"age": self.age, "assignment": list(self.assignment), "delivered": self.delivered}


def kuhn_munkres(w):
    """The assignment of each row of the integer matrix `w` to a distinct column that
    maximises the summed weights: the total and each row's column. The server's solver
    (policy/src/hierarchy/assign.rs, pathfinding's kuhn_munkres) step for step, so that ties
    between optimal assignments break the same way; scipy finds the same optimum but may
    return another of the tied assignments."""
    rows, cols = len(w), len(w[0])
    xy, yx = [None] * rows, [None] * cols
    lx, ly = [max(r) for r in w], [0] * cols
    for root in range(rows):
        alternating, tree = [None] * cols, [root]
        slack = [lx[root] + ly[y] - w[root][y] for y in range(cols)]
        slackx = [root] * cols
        while True:
            delta, x, y = None, 0, 0
            for yy in range(cols):
                if alternating[yy] is None and (delta is None or slack[yy] < delta):
                    delta, x, y = slack[yy], slackx[yy], yy
            if delta > 0:
                for t in tree:
                    lx[t] -= delta
                for yy in range(cols):
                    if alternating[yy] is not None:
                        ly[yy] += delta
                    else:
                        slack[yy] -= delta
            alternating[y] = x
            if yx[y] is None:
                end = y
                break
            x = yx[y]
            tree.append(x)
            for yy in range(cols):
                if alternating[yy] is None:
                    alt = lx[x] + ly[yy] - w[x][yy]
                    if slack[yy] > alt:
                        slack[yy], slackx[yy] = alt, x
        y = end
        while y is not None:
            x = alternating[y]
            if x is None:
                break
            prev = xy[x]
            yx[y], xy[x] = x, y
            y = prev
    return sum(lx) + sum(ly), [0 if c is None else c for c in xy]


def solve(w):
    """The optimal assignment of `w` (rows <= columns), the server's among ties, checked
    against scipy's linear_sum_assignment."""
    total, cols = kuhn_munkres(w)
    arr = np.array(w, dtype=np.int64)
    r, c = linear_sum_assignment(arr, maximize=True)
    if int(arr[r, c].sum()) != total:
        raise SystemExit(f"assignment solver disagrees with scipy on {w}")
    return total, cols


def scaled(c):
    # The solver takes integers: thousandths, truncated (float32 product), negated.
    return -int(F(c) * F(1000.0))


def assign_slots(view, n, cost, idle, idle_for_all):
    """The optimal assignment of robots to box slots (Hierarchy::assign_slots)."""
    visible = [b for b, v in enumerate(view.boxes) if v is not None]
    large = [b for b in visible if view.boxes[b].large][:MAX_LARGE]
    small = [b for b in visible if not view.boxes[b].large]
    nl, ns = len(large), len(small)
    pair = [[scaled(cost(i, b, F(0.5))) for b in large] for i in range(n)]
    single = [[scaled(cost(i, b, F(1.0))) for b in small] for i in range(n)]
    idle_w = [scaled(idle(i)) for i in range(n)]
    best = None
    for subset in range(1 << nl):
        taken = [k for k in range(nl) if subset & (1 << k)]
        if 2 * len(taken) > n:
            continue
        slots = [("p", k) for k in taken for _ in range(2)] + [("s", k) for k in range(ns)]
        idle_slots = n if idle_for_all else max(0, n - len(slots))
        slots += [("i", 0)] * idle_slots
        if n > len(slots):
            continue
        w = [[pair[i][k] if s == "p" else single[i][k] if s == "s" else idle_w[i]
              for s, k in slots] for i in range(n)]
        total, cols = solve(w)
        total = -total

        def box_of(c):
            s, k = slots[c]
            return large[k] if s == "p" else small[k] if s == "s" else -1

        got = [box_of(c) for c in cols]
        broken = sum(1 for k in taken if got.count(large[k]) < 2)
        # A joint decision's idle score is a log-probability, which can be below the scripted
        # idle cost: there a broken pair costs as much as a forbidden slot.
        broken_cost = FORBIDDEN_COST if idle_for_all else IDLE_COST
        total = F(F(total) / F(1000.0)) + F(F(broken) * broken_cost)
        if best is None or total < best[0]:
            best = (total, got)
    return [-1] * n if best is None else best[1]


def fill_idle(view, assign, allowed, idle):
    """Idle robots help the nearest large box being pushed, else the nearest box ("any") or
    the nearest large box ("large")."""
    visible = [b for b, v in enumerate(view.boxes) if v is not None]
    worked = [b for b in assign if b >= 0 and view.boxes[b] is not None and view.boxes[b].large]
    if worked:
        pool = worked
    elif idle == "large":
        pool = [b for b in visible if view.boxes[b].large]
    else:
        pool = visible
    for i, slot in enumerate(assign):
        if slot >= 0:
            continue
        best = None
        for b in pool:
            if not allowed(i, b):
                continue
            d = dist(view.robots[i], view.boxes[b].pos)
            if best is None or d < best[0]:
                best = (d, b)
        if best is not None:
            assign[i] = best[1]


def blocked(spec, view, b):
    """Whether box b's straight path to its goal passes through another present box
    (Hierarchy::blocked: footprints inflated by a robot's width overlap along the way)."""
    v = view.boxes[b]
    if v is None:
        return False
    sizes = spec["view"]["box_sizes"]
    p, g = v.pos, v.goal
    d = (F(g[0] - p[0]), F(g[1] - p[1]))
    len2 = F(F(d[0] * d[0]) + F(d[1] * d[1]))
    if len2 < F(1e-6):
        return False
    for k, o in enumerate(view.boxes):
        if o is None or k == b:
            continue
        t = F(F(F(F(o.pos[0] - p[0]) * d[0]) + F(F(o.pos[1] - p[1]) * d[1])) / len2)
        t = min(max(t, F(0.0)), F(1.0))
        closest = (F(p[0] + F(t * d[0])), F(p[1] + F(t * d[1])))
        clear = F(F(F(np.sqrt(F(0.5))) * F(F(sizes[b]) + F(sizes[k]))) + F(0.15))
        if t > F(0.0) and dist(closest, o.pos) < clear:
            return True
    return False


def scripted_assign(spec, view, current):
    hl = spec["high_level"]["assignment"]
    keep_bonus, goal_weight = F(hl["keep_bonus"]), F(hl["goal_weight"])
    blocked_penalty, large_penalty = F(hl["blocked_penalty"]), F(hl["large_penalty"])
    n = view.robots.shape[0]
    if all(v is None for v in view.boxes):
        return [-1] * n
    box_cost = []
    for b, v in enumerate(view.boxes):
        c = blocked_penalty if blocked_penalty != F(0.0) and blocked(spec, view, b) else F(0.0)
        box_cost.append(F(c + (large_penalty if v is not None and v.large else F(0.0))))

    def cost(i, b, share):
        v = view.boxes[b]
        keep = keep_bonus if i < len(current) and current[i] == b else F(0.0)
        c = F(F(dist(view.robots[i], v.pos) + F(F(goal_weight * dist(v.pos, v.goal)) * share)) - keep)
        return F(c + box_cost[b])

    a = assign_slots(view, n, cost, lambda i: IDLE_COST, False)
    fill_idle(view, a, lambda i, b: True, spec["high_level"]["idle"])
    return a


def joint_assign(view, scores, boxes):
    n = scores.shape[0]

    def cost(i, b, share):
        s = scores[i, b]
        return F(-s) if s > MASKED_SCORE else FORBIDDEN_COST

    a = assign_slots(view, n, cost, lambda i: F(-scores[i, boxes]), True)
    return [-1 if b >= 0 and scores[i, b] <= MASKED_SCORE else b for i, b in enumerate(a)]


def pair_up(view, a):
    def is_large(b):
        return b >= 0 and view.boxes[b] is not None and view.boxes[b].large

    for b, v in enumerate(view.boxes):
        if v is None or not v.large or a.count(b) != 1:
            continue
        best = None
        for j in range(len(a)):
            if is_large(a[j]):
                continue
            key = (a[j] >= 0, dist(view.robots[j], v.pos))
            if best is None or key < best[0]:
                best = (key, j)
        if best is not None:
            a[best[1]] = b


class Policy:
    def __init__(self, model):
        path = pathlib.Path(model)
        if path.is_dir():
            spec_path = path / "policy.json"
            if not spec_path.exists():
                found = [p for p in sorted(path.glob("*.json")) if p.with_suffix(".onnx").exists()]
                if not found:
                    sys.exit(f"{path}: no policy.json (run boxpush export)")
                spec_path = found[0]
        else:
            spec_path = path.with_suffix(".json")
        self.spec = json.loads(spec_path.read_text())
        model_path = spec_path.parent / self.spec["model"]
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        self.low = ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
        self.high_level = self.spec["high_level"]
        self.kind = self.high_level["kind"]
        self.high = None
        if self.kind == "learned":
            self.high = ort.InferenceSession(
                str(spec_path.parent / self.high_level["model"]), opts,
                providers=["CPUExecutionProvider"])
        self.agents, self.obs_dim = self.spec["agents"], self.spec["obs_dim"]
        self.params = [o.name for o in self.low.get_outputs()][1:3]

    def decide(self, raws, plans):
        """Advances each env's plan as Agent::prepare does; returns the assignments [E, N]."""
        views = [View(self.spec, r) for r in raws]
        every = self.high_level["decide_every"]
        n = self.agents

        def needs(view, plan):
            return (len(plan.assignment) != n or view.episode_start
                    or view.delivered != plan.delivered or plan.age >= every
                    or any(b >= 0 and (b >= len(view.boxes) or view.boxes[b] is None)
                           for b in plan.assignment))

        def commit(view, plan, a):
            plan.assignment, plan.age, plan.delivered = [int(x) for x in a], 0, view.delivered

        if self.kind == "scripted":
            for view, plan in zip(views, plans):
                if needs(view, plan):
                    keep = [] if view.episode_start else plan.assignment
                    commit(view, plan, scripted_assign(self.spec, view, keep))
                else:
                    plan.age += 1
        else:
            due = [e for e in range(len(plans)) if needs(views[e], plans[e])]
            for e, plan in enumerate(plans):
                if e not in due:
                    plan.age += 1
                elif views[e].episode_start:
                    plans[e] = Plan()
            if due:
                current = np.array([plans[e].assignment or [-1] * n for e in due], dtype=np.int64)
                lp = self.high.run(["log_probs"], {"obs": raws[due], "assignment": current})[0]
                boxes = lp.shape[2] - 1
                for k, e in enumerate(due):
                    view, scores = views[e], lp[k]
                    if self.high_level["joint"]:
                        a = joint_assign(view, scores, boxes)
                        fill_idle(view, a, lambda i, b: scores[i, b] > MASKED_SCORE,
                                  self.high_level["idle"])
                    else:
                        a = [int(c) if c < boxes else -1 for c in np.argmax(scores, axis=1)]
                        if self.high_level["pair_large"]:
                            pair_up(view, a)
                    commit(view, plans[e], a)
        return np.array([p.assignment for p in plans], dtype=np.int64)

    def act(self, raws, plans):
        """Deterministic actions `[E, N, A]`, the distribution's parameters, the assignments."""
        feeds = {"obs": raws}
        assignment = None
        if self.kind != "none":
            assignment = self.decide(raws, plans)
            feeds["assignment"] = assignment
        out = self.low.run(["action"] + self.params, feeds)
        return out[0], dict(zip(self.params, out[1:])), assignment


def read_obs(value, per_env):
    value = value.get("obs", value) if isinstance(value, dict) else value
    flat = []

    def walk(v):
        if isinstance(v, list):
            for x in v:
                walk(x)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            flat.append(v)
        else:
            raise SystemExit(f"obs must contain only numbers, found {v!r}")

    walk(value)
    obs = np.array(flat, dtype=F)
    if len(obs) == 0 or len(obs) % per_env or not np.all(np.isfinite(obs)):
        raise SystemExit(f"obs has {len(obs)} floats; expected num_envs x {per_env} finite floats")
    return obs


def f32(x):
    """A float32 as a Python float: printed with the digits `boxpush act` prints (serde_json
    writes an f32 action as the shortest decimal of its f64 value)."""
    return float(F(x))


def answer(policy, raws, plans, with_dist):
    action, params, assignment = policy.act(raws, plans)
    a = action.shape[2]
    rows = lambda t: [[f32(x) for x in r] for r in t.reshape(-1, a)]
    out = {
        "actions": rows(action),
        "assignment": [] if assignment is None else assignment.tolist(),
        "hierarchy": policy.kind,
        "policy_version": int(policy.spec["policy_version"]),
        "scenario": policy.spec["scenario"],
    }
    if with_dist:
        out.update({k: rows(v) for k, v in params.items()})
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="boxpush export's folder or .onnx file")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--obs-json", help="observations, as boxpush act --obs-json reads them")
    src.add_argument("--episode", help="one observation per line, plans carried ('-': stdin)")
    ap.add_argument("--with-dist", action="store_true",
                    help="also print the distribution's parameters (mean/log_std or alpha/beta)")
    args = ap.parse_args()
    policy = Policy(args.model)
    per_env = policy.agents * policy.obs_dim
    dump = lambda v: json.dumps(v, sort_keys=True, separators=(",", ":"))
    if args.obs_json:
        obs = read_obs(json.loads(pathlib.Path(args.obs_json).read_text()), per_env)
        raws = obs.reshape(-1, policy.agents, policy.obs_dim)
        plans = [Plan() for _ in range(raws.shape[0])]
        print(dump(answer(policy, raws, plans, args.with_dist)))
        return
    lines = sys.stdin if args.episode == "-" else open(args.episode)
    plans = None
    for line in lines:
        if not line.strip():
            continue
        obs = read_obs(json.loads(line), per_env)
        raws = obs.reshape(-1, policy.agents, policy.obs_dim)
        if plans is None or len(plans) != raws.shape[0]:
            plans = [Plan() for _ in range(raws.shape[0])]
        out = answer(policy, raws, plans, args.with_dist)
        if policy.kind != "none":
            out["plans"] = [p.to_json() for p in plans]
        print(dump(out), flush=True)


if __name__ == "__main__":
    main()
