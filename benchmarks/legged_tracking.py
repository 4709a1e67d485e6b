"""How well the Go2 trot tracks ``(vx, vy, yaw rate)``: step responses, RMS errors, falls.

Everything runs in the real env (``TransportEnv(..., robot="go2")``) in an open arena, so
it measures what a high-level policy gets. Per control step (0.175 s) the *achieved*
command is the robot's mean body-frame velocity over the step (its displacement rotated
by its mid-step heading, over the step's duration) and its mean yaw rate; the error is
achieved minus commanded.

1. **Step responses** (one robot alone, and the team): zero, then a step in each axis.
2. **RMS tracking error over random command sequences** within the command bounds
   (held 4 to 12 steps each; 0.7 to 2.1 s):
   - ``single``: one robot alone (the payload a small puck on its platform), any command;
   - ``team_translate``: the team with the rod, the same world-frame translation for both
     robots (each robot's body-frame command is it rotated by its own heading);
   - ``team_turn_in_place``: no translation, each robot its own yaw rate (the platforms
     turn under the rod);
   - ``team_rotate``: the whole team turns about the rod's centre, each robot moving at
     ``omega x r_i`` and yawing at ``omega``;
   - ``team_disagree`` (reported, no target): independent random commands, which a rigid
     rod cannot allow.
   Errors are given over all steps and in steady state (the step right after a command
   change left out), and by the number of control steps since the last change (where the
   RMS comes from: the transient of a command jump or the steady state).
3. **Falls** in ``--episodes`` random-command team episodes of 200 steps (rod-consistent
   commands, the kind drawn per segment), and in ``--disagree-episodes`` with
   disagreeing commands.

``--fit-planar`` fits the planar stand-in (:class:`~torchrl_collab.envs.controllers.
TrackingLag`): per axis, the time constant of a first-order lag whose step-mean response
matches the team's step response best, and the noise (standard deviation of the achieved
command about its mean once settled).

``--calibrate`` instead fits the trot's open-loop map (calibration and integral off):
per axis, the achieved command against the commanded one over the bounds, as
``achieved = gain * command + offset``; these are the defaults of
:class:`~torchrl_collab.envs.gait.Go2GaitController`'s ``calibration_gain`` and
``calibration_offset``.

Usage::

    python benchmarks/legged_tracking.py                       # writes docs/results/
    python benchmarks/legged_tracking.py --episodes 1000 --envs 300 --json out.json
    python benchmarks/legged_tracking.py --calibrate
    python benchmarks/legged_tracking.py --fit-planar
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from torchrl_collab.envs import Go2GaitController, TeamSpec, TransportEnv
from torchrl_collab.envs.scenes import Region, TransportScene

#: An arena with nothing in it: the team never arrives (destination far away).
OPEN = TransportScene("open", (), Region((0.0, 0.0), (1.0, 1.0)), (1e3, 0.0), (-20, 20, -20, 20))


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


class Tracker:
    """Steps an env under commands and measures the achieved body-frame command."""

    def __init__(self, env: TransportEnv):
        self.env = env
        self.td = env.reset()

    def state(self):
        return self.td["agents", "position"].clone(), self.td["agents", "yaw"][..., 0].clone()

    def step(self, command: torch.Tensor):
        """One control step under ``command`` ``[B, n, 3]``; returns (achieved, fell, done)."""
        p0, y0 = self.state()
        self.td.set(("agents", "action"), command)
        out, self.td = self.env.step_and_maybe_reset(self.td)
        nxt = out["next"]
        p1, y1 = nxt["agents", "position"], nxt["agents", "yaw"][..., 0]
        dt = self.env.control_dt
        turn = _wrap(y1 - y0)
        mid = y0 + turn / 2
        d = p1 - p0
        vx = (mid.cos() * d[..., 0] + mid.sin() * d[..., 1]) / dt
        vy = (-mid.sin() * d[..., 0] + mid.cos() * d[..., 1]) / dt
        achieved = torch.stack([vx, vy, turn / dt], -1)
        return achieved, nxt["agents", "fell"][..., 0], nxt["done"][..., 0]


class Commands:
    """Random command segments of one kind, held 4 to 12 control steps per env.

    A segment draws its parameters (a body-frame command, a world-frame velocity, yaw
    rates, or the team's turn rate); :meth:`next` turns them into body-frame commands
    at the robots' current headings and positions, ``[B, n, 3]``.
    """

    KINDS = ("single", "team_translate", "team_turn_in_place", "team_rotate", "team_disagree")

    def __init__(
        self,
        kinds: tuple[str, ...],
        num_envs: int,
        n: int,
        bounds: torch.Tensor,
        gen: torch.Generator,
    ):
        self.kinds, self.B, self.n, self.bounds, self.gen = kinds, num_envs, n, bounds, gen
        self.kind = torch.zeros(num_envs, dtype=torch.long)
        self.hold = torch.zeros(num_envs, dtype=torch.long)
        self.body = torch.zeros(num_envs, n, 3)  # single / disagree
        self.world = torch.zeros(num_envs, 1, 2)  # translate
        self.turns = torch.zeros(num_envs, n)  # turn in place
        self.omega = torch.zeros(num_envs, 1)  # rotate
        # the team turns about the rod centre: keep every robot within its speed bound
        self.max_omega = min(float(bounds[2]), float(bounds[1]) / 0.6)

    def _u(self, *shape):
        return 2 * torch.rand(*shape, generator=self.gen) - 1

    def next(self, pos: torch.Tensor, yaw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Commands for this step and the mask of envs whose segment just changed."""
        changed = self.hold == 0
        k = int(changed.sum())
        if k:
            self.kind[changed] = torch.randint(len(self.kinds), (k,), generator=self.gen)
            self.body[changed] = self._u(k, self.n, 3) * self.bounds
            self.world[changed] = self._u(k, 1, 2) * self.bounds[1]
            self.turns[changed] = self._u(k, self.n) * self.bounds[2]
            self.omega[changed] = self._u(k, 1) * self.max_omega
            self.hold[changed] = torch.randint(4, 13, (k,), generator=self.gen)
        self.hold -= 1
        c, s = yaw.cos(), yaw.sin()

        def to_body(v):  # world planar velocity [B, n, 2] -> body frame
            return torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)

        zeros = torch.zeros(self.B, self.n)
        r = pos - pos.mean(1, keepdim=True)
        spin = torch.stack([-self.omega * r[..., 1], self.omega * r[..., 0]], -1)
        options = {
            "single": self.body,
            "team_disagree": self.body,
            "team_translate": torch.cat(
                [to_body(self.world.expand(-1, self.n, 2)), zeros[..., None]], -1
            ),
            "team_turn_in_place": torch.stack([zeros, zeros, self.turns], -1),
            "team_rotate": torch.cat([to_body(spin), self.omega.expand(-1, self.n)[..., None]], -1),
        }
        stacked = torch.stack([options[name] for name in self.kinds], 1)  # [B, K, n, 3]
        return stacked[torch.arange(self.B), self.kind], changed


#: Buckets of the error by control steps since the last command change: 0, 1, ..., and
#: the last for every later step.
AGE_BUCKETS = 6


def rms_run(kind: str, *, num_envs: int, steps: int, seed: int, threads: int) -> dict:
    team = TeamSpec(n_robots=1) if kind == "single" else TeamSpec()
    env = TransportEnv(
        OPEN,
        num_envs=num_envs,
        robot="go2",
        seed=seed,
        num_threads=threads,
        team=team,
        max_steps=10_000,
    )
    tracker = Tracker(env)
    bounds = torch.as_tensor(team.robot.command_bounds, dtype=torch.float32)
    source = Commands((kind,), num_envs, env.n_agents, bounds, torch.Generator().manual_seed(seed))
    errors, steady, ages, falls = [], [], [], 0
    age = torch.zeros(num_envs, dtype=torch.long)  # control steps since the command changed
    for _ in range(steps):
        command, changed = source.next(*tracker.state())
        age = torch.where(changed, 0, age + 1)
        achieved, fell, _ = tracker.step(command)
        err = achieved - command
        errors.append(err.reshape(-1, 3))
        steady.append(err[~changed].reshape(-1, 3))
        ages.append(age[:, None].expand(-1, env.n_agents).reshape(-1))
        falls += int(fell.any(-1).sum())
    errors, steady, ages = torch.cat(errors), torch.cat(steady), torch.cat(ages)
    # the error k control steps after a change (k = 0 the step of the change; the last
    # bucket holds every later step): where the RMS comes from
    by_age = [
        errors[(ages == k) if k < AGE_BUCKETS - 1 else (ages >= k)].pow(2).mean(0).sqrt().tolist()
        for k in range(AGE_BUCKETS)
    ]
    rms = errors.pow(2).mean(0).sqrt().tolist()
    rms_steady = steady.pow(2).mean(0).sqrt().tolist()
    return {
        "kind": kind,
        "envs": num_envs,
        "steps": steps,
        "falls": falls,
        "rms_vx": rms[0],
        "rms_vy": rms[1],
        "rms_yaw_rate": rms[2],
        "steady_rms_vx": rms_steady[0],
        "steady_rms_vy": rms_steady[1],
        "steady_rms_yaw_rate": rms_steady[2],
        "rms_by_steps_since_change": by_age,
    }


def step_responses(*, threads: int) -> dict:
    out = {}
    # robots facing +x, side by side under the rod: a body-frame step is a world one
    facing = TransportScene(
        "open",
        (),
        Region((0.0, 0.0), (0.0, 0.0)),
        (1e3, 0.0),
        (-20, 20, -20, 20),
        heading_range=(math.pi / 2, math.pi / 2),
        robot_yaw_range=(0.0, 0.0),
    )
    for label, team in (("single", TeamSpec(n_robots=1)), ("team", TeamSpec())):
        env = TransportEnv(
            facing,
            num_envs=3,
            robot="go2",
            seed=0,
            num_threads=threads,
            team=team,
            max_steps=10_000,
        )
        tracker = Tracker(env)
        n = env.n_agents
        command = torch.zeros(3, n, 3)
        series = []
        for t in range(24):
            if t == 4:  # env 0: vx, env 1: vy, env 2: yaw rate (in place for the team)
                command[0, :, 0], command[1, :, 1], command[2, :, 2] = 0.8, 0.4, 1.0
            achieved, _, _ = tracker.step(command)
            series.append((command[:, 0].clone(), achieved[:, 0].clone()))
        out[label] = {
            "command": torch.stack([c for c, _ in series]).tolist(),
            "achieved": torch.stack([a for _, a in series]).tolist(),
        }
    return out


def fall_episodes(kind: str, *, episodes: int, num_envs: int, seed: int, threads: int) -> dict:
    env = TransportEnv(OPEN, num_envs=num_envs, robot="go2", seed=seed, num_threads=threads)
    tracker = Tracker(env)
    bounds = torch.as_tensor(env.team.robot.command_bounds, dtype=torch.float32)
    kinds = (
        ("team_translate", "team_turn_in_place", "team_rotate")
        if kind == "consistent"
        else ("team_disagree",)
    )
    source = Commands(kinds, num_envs, env.n_agents, bounds, torch.Generator().manual_seed(seed))
    finished = falls = 0
    start = time.perf_counter()
    rounds = math.ceil(episodes / num_envs)
    for _ in range(rounds * env.max_steps):
        command, _ = source.next(*tracker.state())
        _, fell, done = tracker.step(command)
        falls += int((fell.any(-1) & done).sum())
        finished += int(done.sum())
    return {
        "commands": kind,
        "episodes": finished,
        "falls": falls,
        "falls_per_1000": 1000.0 * falls / max(finished, 1),
        "seconds": time.perf_counter() - start,
    }


def calibrate(*, threads: int, levels: int = 5, steps: int = 20) -> dict:
    """Open-loop fit of ``achieved = gain * command + offset`` per axis (one robot)."""
    bounds = torch.as_tensor(TeamSpec().robot.command_bounds, dtype=torch.float32)
    grid = torch.linspace(-1, 1, levels)
    command = torch.zeros(3 * levels, 1, 3)
    for axis in range(3):
        command[axis * levels : (axis + 1) * levels, 0, axis] = grid * bounds[axis]
    raw = Go2GaitController(
        calibration_gain=(1.0, 1.0, 1.0), calibration_offset=(0.0, 0.0, 0.0), integral=0.0
    )
    env = TransportEnv(
        OPEN,
        num_envs=3 * levels,
        robot="go2",
        seed=0,
        num_threads=threads,
        team=TeamSpec(n_robots=1),
        max_steps=10_000,
        controller=raw,
    )
    tracker = Tracker(env)
    achieved = torch.stack([tracker.step(command)[0] for _ in range(steps)])[steps // 4 :]
    mean = achieved.mean(0)[:, 0]  # [3 * levels, 3]
    fit = {}
    for axis, name in enumerate(("vx", "vy", "yaw_rate")):
        rows = slice(axis * levels, (axis + 1) * levels)
        x, y = command[rows, 0, axis], mean[rows, axis]
        design = torch.stack([x, torch.ones_like(x)], -1)
        gain, offset = torch.linalg.lstsq(design, y[:, None]).solution[:, 0].tolist()
        fit[name] = {"gain": gain, "offset": offset, "command": x.tolist(), "achieved": y.tolist()}
    return fit


def fit_planar(responses: dict, *, step_at: int = 4, dt: float = 0.175) -> dict:
    """First-order lag and noise per axis from the team's step responses (see the module)."""
    command = torch.tensor(responses["team"]["command"])  # [T, env, 3]
    achieved = torch.tensor(responses["team"]["achieved"])
    taus = torch.linspace(0.02, 0.6, 117)
    k = torch.arange(command.shape[0] - step_at, dtype=torch.float32)
    fit = {}
    for axis, name in enumerate(("vx", "vy", "yaw_rate")):
        target = float(command[-1, axis, axis])
        seen = achieved[step_at:, axis, axis] / target
        # the mean over step k of 1 - exp(-t / tau) after a step at t = 0
        model = 1 - (taus[:, None] / dt) * (1 - torch.exp(-dt / taus[:, None])) * torch.exp(
            -k[None] * dt / taus[:, None]
        )
        settled = seen[-10:]
        scaled = model * settled.mean()
        best = int((scaled - seen).pow(2).sum(-1).argmin())
        fit[name] = {
            "time_constant": float(taus[best]),
            "noise_std": float((achieved[-10:, axis, axis]).std()),
        }
    return fit


def plot(responses: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(11, 5.5), sharex=True)
    names = ("vx [m/s]", "vy [m/s]", "yaw rate [rad/s]")
    for row, label in enumerate(("single", "team")):
        cmd = torch.tensor(responses[label]["command"])  # [T, env, 3]
        ach = torch.tensor(responses[label]["achieved"])
        t = torch.arange(cmd.shape[0]) * 0.175
        for k in range(3):
            ax = axes[row, k]
            ax.step(t, cmd[:, k, k], where="pre", color="k", lw=1.2, label="command")
            ax.step(t, ach[:, k, k], where="pre", color="tab:red", lw=1.2, label="achieved")
            ax.set_title(f"{label}: {names[k]}", fontsize=10)
            ax.grid(alpha=0.3)
    axes[1, 0].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Go2 trot: step responses (mean body-frame velocity per 0.175 s control step)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=50, help="envs of the RMS runs")
    parser.add_argument("--steps", type=int, default=200, help="control steps of the RMS runs")
    parser.add_argument("--episodes", type=int, default=1000, help="team episodes for falls")
    parser.add_argument(
        "--disagree-episodes",
        type=int,
        default=250,
        help="team episodes with disagreeing commands (reported)",
    )
    parser.add_argument("--fall-envs", type=int, default=300)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default="docs/results/legged_tracking.json")
    parser.add_argument("--plot", default="docs/results/legged_tracking.png")
    parser.add_argument(
        "--calibrate", action="store_true", help="fit the open-loop command map instead (prints it)"
    )
    parser.add_argument(
        "--fit-planar",
        action="store_true",
        help="fit the planar stand-in's lag and noise instead (prints it)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.fit_planar:
        fit = fit_planar(step_responses(threads=args.threads))
        for name, row in fit.items():
            print(
                f"{name:>9}: time constant {row['time_constant']:.3f} s, "
                f"noise {row['noise_std']:.3f}"
            )
        taus = tuple(round(fit[k]["time_constant"], 2) for k in ("vx", "vy", "yaw_rate"))
        noise = tuple(round(fit[k]["noise_std"], 2) for k in ("vx", "vy", "yaw_rate"))
        print(f"TrackingLag(time_constants={taus}, noise_std={noise})")
        return
    if args.calibrate:
        fit = calibrate(threads=args.threads)
        for name, row in fit.items():
            print(f"{name:>9}: achieved = {row['gain']:.3f} * command + {row['offset']:+.3f}")
        gains = tuple(round(fit[k]["gain"], 2) for k in ("vx", "vy", "yaw_rate"))
        offsets = tuple(round(fit[k]["offset"], 2) for k in ("vx", "vy", "yaw_rate"))
        print(f"calibration_gain={gains}, calibration_offset={offsets}")
        return

    results = {"rms": [], "falls": []}
    responses = step_responses(threads=args.threads)
    results["step_responses"] = responses
    for kind in ("single", "team_translate", "team_turn_in_place", "team_rotate", "team_disagree"):
        row = rms_run(
            kind, num_envs=args.envs, steps=args.steps, seed=args.seed, threads=args.threads
        )
        results["rms"].append(row)
        print(
            f"{kind:>20}: RMS vx {row['rms_vx']:.3f} vy {row['rms_vy']:.3f} m/s, "
            f"yaw rate {row['rms_yaw_rate']:.3f} rad/s (steady {row['steady_rms_vx']:.3f} "
            f"{row['steady_rms_vy']:.3f} {row['steady_rms_yaw_rate']:.3f}); "
            f"falls {row['falls']}",
            flush=True,
        )
        ages = ", ".join(
            f"{k}{'+' if k == AGE_BUCKETS - 1 else ''}: " + "/".join(f"{v:.2f}" for v in rms)
            for k, rms in enumerate(row["rms_by_steps_since_change"])
        )
        print(f"{'':>20}  by steps since the change (vx/vy/yaw rate): {ages}", flush=True)
    for kind, episodes in (("consistent", args.episodes), ("disagree", args.disagree_episodes)):
        if episodes:
            row = fall_episodes(
                kind,
                episodes=episodes,
                num_envs=args.fall_envs,
                seed=args.seed,
                threads=args.threads,
            )
            results["falls"].append(row)
            print(
                f"falls, {kind} commands: {row['falls']} in {row['episodes']} episodes "
                f"({row['falls_per_1000']:.1f} per 1000; {row['seconds']:.0f} s)",
                flush=True,
            )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    if args.plot:
        plot(responses, Path(args.plot))


if __name__ == "__main__":
    main()
