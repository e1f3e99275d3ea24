"""Online training of TD-MPC2 with a PRISM world model on DMC, Gymnasium and MyoSuite tasks (paper §IV; TD-MPC2's loop).

    python train.py --task walker-run --num-experts 4
    python train.py --tasks walker --steps 300000   # multi-task: walker-stand, -walk, -run
    python train.py --resume runs/walker-run__prism-k4__s1

Writes runs/{run_name}/: config.json, eval.csv (step,reward,seed; env steps), train.csv, checkpoint.pt (to resume; mostly
the replay buffer, not for git) and, at the end, model.pt (weights only). Every step flag counts environment steps.
Multi-task (TD-MPC2's recipe): one agent and one buffer, episode e collects task e % num_tasks, observations zero-padded
to the largest task's and actions masked to each task's own; eval.csv gains a task column, eval_summary.csv the score
(mean return / 1000). Reading order: Args; main(), the loop, and its parts; the effective config; Run and Logs; the
checkpoint files; the command line.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import errno
import fcntl
import importlib.util
import io
import json
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro
from tqdm import tqdm

import envs
import prism
import tdmpc


@dataclass
class Args:
    task: str | None = None
    """DMC task by TD-MPC2's name (walker-run, the default; cup-catch, ...), Gymnasium id (Hopper-v5) or MyoSuite's (myo-reach)"""
    tasks: list[str] | None = None
    """multi-task training on 2 or more tasks instead of --task: names and/or named sets (mt30, walker, cheetah, cartpole)"""
    steps: int = 1_000_000  # total environment steps
    seed: int = 1  # random seed (torch, numpy, environment)
    run_dir: str | None = None
    """output directory (default runs/{task}__{block}__s{seed}, e.g. runs/walker-run__prism-k4__s1; multi-task: the set's name)"""
    resume: str | None = None  # continue the run in this directory from its checkpoint (flags not given: its config.json's)
    device: str = "auto"  # torch device: auto (CUDA if present), cpu, cuda, cuda:1, ...
    threads: int = 0  # torch CPU threads (0: torch's default); use 1 for runs that share the machine
    compile: bool = False  # torch.compile the planner and the losses (TDMPC2.compile; opt-in, eager is the reference)
    precision: tdmpc.Precision = "fp32"
    """bf16: matmuls in bfloat16 under torch.autocast, the rest float32 (fast only with bf16 units: recent GPUs, AMX CPUs)"""
    track: bool = False  # log to Weights & Biases (needs `pip install wandb`)
    wandb_project: str = "prism-wm"  # W&B project when --track
    save_video: bool = False  # write an MP4 of the first evaluation episode at each evaluation
    eval_freq: int = 10_000  # evaluate every this many environment steps
    eval_episodes: int = 10  # episodes per evaluation
    checkpoint_freq: int = 10_000  # save checkpoint.pt every this many environment steps (at episode ends) and at the end
    log_freq: int = 1000  # write a train.csv row every this many environment steps
    seed_steps: int | None = None
    """env steps of random actions before learning (default 2 x max(1000, 5 x episode length); multi-task: whole rounds)"""
    episode_length: int | None = None
    """agent steps per episode (default the task's: DMC's 1000 env steps, a Gymnasium time limit, MyoSuite's 100; over the
    action repeat: DMC's 500 at action repeat 2 is every published curve's)"""
    action_repeat: int | None = None  # env steps per agent step (default TD-MPC2's: 2 on DMC, 1 on Gymnasium and MyoSuite)
    skip_nonfinite: bool = False  # skip (and count) an update whose loss, gradient or gate is NaN/inf instead of stopping
    buffer_size: int | None = None  # replay capacity in environment steps (default: --steps, so nothing is overwritten)
    preset: Literal["auto", "small", "paper"] = "auto"
    """small: the committed runs' CPU settings (width 128, latent 64, MPPI 64 x 2, batch 64, 100k env steps, 3 episodes);
    paper: TD-MPC2's defaults (model size 5, 1M env steps); auto: paper on CUDA, else small. Typed flags always win"""
    agent: Annotated[tdmpc.AgentConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=tdmpc.AgentConfig)


SMALL = dict(model_size=1, mlp_dim=128, enc_dim=128, latent_dim=64, num_samples=64, iterations=2, num_elites=16, num_pi_trajs=8)
PRESETS = {"small": (dict(steps=100_000, eval_episodes=3), SMALL | dict(batch_size=64)), "paper": ({}, {})}  # (Args, AgentConfig)
NOTES = {  # the first line of a run whose preset was left to auto; the paper's preset on a CPU
    "small": "no GPU here: training --preset small, the committed runs' CPU settings (walker-run: a return of about 500 at "
    "100k env steps, about an hour on one core); --preset paper trains the paper's (TD-MPC2 model size 5, 1M env steps)",
    "paper": "CUDA: training --preset paper, TD-MPC2's settings (model size 5, 1M env steps); --preset small is the quick one",
    "paper on a CPU": "note: --preset paper on a CPU plans a few agent steps/s, its first evaluation takes long; --preset small "
    "is quick",
}


def main(args: Args, auto_preset: bool = False) -> None:
    """Train with the config of parse_args; auto_preset: the preset was left to auto (the first line then says which)."""
    args, run_dir, run_name = prepare(args)
    if auto_preset:
        say(NOTES[args.preset])
    lock = lock_run_dir(run_dir)  # held until this process ends, however it ends  # noqa: F841
    run = Run(args, run_dir)
    agent, buffer, AR = run.agent, run.buffer, args.action_repeat
    step, episode, skipped = run.restore() if args.resume else (0, 0, 0)  # agent steps, episodes, skipped updates
    (run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(args), indent=2) + "\n")
    logs, stop = Logs(run, run_name, step), Stop()
    next_checkpoint = next_multiple(step * AR, args.checkpoint_freq)  # env steps, as run.next_eval
    try:
        while step < run.total_steps and not stop.requested:
            if step * AR >= run.next_eval:  # at the first episode start at or past each multiple of --eval-freq
                evaluate_tasks(run, step, logs, stop)
                run.next_eval = next_multiple(step * AR, args.eval_freq)
            i = episode % len(run.task_names)  # round-robin over the tasks, episode by episode
            env, task = run.train_envs[i], (i if run.multitask else None)
            obs, done = env.reset(), False
            seen = {"obs": [obs], "action": [], "reward": []}
            while not done and not stop.requested and step < run.total_steps:  # the last episode may be cut at --steps
                if step < run.seed_steps:  # random in the task's own dimensions, 0 in the padded ones
                    action = envs.pad(run.np_rng.uniform(-1, 1, run.task_action_dims[i]).astype(np.float32), env.action_dim)
                else:
                    action = agent.act(obs, t0=len(seen["action"]) == 0, task=task)  # masked by the planner
                obs, reward, done, info = env.step(action)
                for key, value in (("obs", obs), ("action", action), ("reward", reward)):
                    seen[key].append(value)
                step += 1
                logs.bar.update(AR)
                if done:  # store the episode before this step's updates (pretraining then sees every seed episode)
                    buffer.add(seen["obs"], seen["action"], seen["reward"], i, info["terminated"])
                if step >= run.seed_steps and buffer.num_starts > 0:
                    skipped = learn(run, step - agent.num_updates - skipped, skipped, stop, logs, step * AR)
            if not done and seen["action"]:  # interrupted or cut at --steps: kept as a truncated episode (like a time limit)
                buffer.add(seen["obs"], seen["action"], seen["reward"], i)
            episode += 1
            logs.episode_end(step, episode, i, sum(seen["reward"]), skipped)
            if step * AR >= next_checkpoint or step >= run.total_steps:
                run.save(step, episode, skipped)
                next_checkpoint = next_multiple(step * AR, args.checkpoint_freq)
        if stop.requested:
            run.save(step, episode, skipped)
            raise KeyboardInterrupt
        evaluate_tasks(run, step, logs, stop, final=True)
        weights = {"config": dataclasses.asdict(args), "agent": agent.weights(), "step": step}
        save_checkpoint(weights, run_dir / "model.pt")  # weights only: what eval.py's analyses load
    except KeyboardInterrupt:
        if stop.in_eval and not stop.requested:  # abandoned evaluation: the agent is as at the last episode end
            run.save(step, episode, skipped)
        logs.close()  # the bar first: its redraw would overwrite the message
        kept = "checkpoint saved" if run.saved_step == step else "stopped at once, the last checkpoint is kept"
        print(f"interrupted at env step {step * AR}, {kept}; continue with: python train.py --resume {run_dir}", file=sys.stderr)
        sys.exit(130)
    finally:
        logs.close()


# ---------------------------------------------------------------- the loop's parts


def learn(run: Run, owed: int, skipped: int, stop: Stop, logs: Logs, env_step: int) -> int:
    """The updates owed at this agent step: all seed steps at once when the seed phase ends (pretraining), then one per
    agent step; a stop request ends the burst (the resumed run owes the rest). Returns the count of non-finite updates
    skipped (--skip-nonfinite); without that flag one stops the run (exit 3)."""
    cfg = run.args.agent
    for _ in range(owed):
        if stop.requested:
            break
        obs, action, reward, task, terminal = run.buffer.sample(cfg.batch_size, run.agent.device)
        task, terminal = task if run.multitask else None, terminal if cfg.episodic else None
        try:
            logs.add(run.agent.update(obs, action, reward, task, terminal))
        except tdmpc.NonFiniteError as e:
            if not run.args.skip_nonfinite:
                raise nonfinite_stop(run, f"{e} (env step {env_step})") from None
            skipped += 1
            say(f"skipped update at env step {env_step}: {e}")
    return skipped


def skipped_on_device(run: Run, env_step: int) -> int:
    """The updates whose optimiser steps the device skipped for a NaN/inf (TDMPC2's deferred checks, on CUDA), read at log
    time: the one host sync they need. Without --skip-nonfinite any is an error; the steps were not applied."""
    count = int(run.agent.skipped_steps)
    if count and not run.args.skip_nonfinite:
        raise nonfinite_stop(run, f"{count} non-finite updates before env step {env_step}, skipped on the device")
    return count


def nonfinite_stop(run: Run, what: str) -> tdmpc.NonFiniteError:
    kept = run.run_dir / "checkpoint.pt"
    return tdmpc.NonFiniteError(f"{what}; the last good checkpoint {kept} is kept (or rerun with --skip-nonfinite)")


def evaluate_tasks(run: Run, step: int, logs: Logs, stop: Stop, final: bool = False) -> None:
    """--eval-episodes episodes of every task with the planner in eval mode, each printed as it ends, under a bar of env
    steps on a terminal (an evaluation of the paper's model on a CPU takes minutes). Ctrl-C stops it at once."""
    args, env_step, returns, successes = run.args, step * run.args.action_repeat, [], []
    total = args.eval_episodes * sum(e.episode_length for e in run.eval_envs) * args.action_repeat
    stop.in_eval = True
    with tqdm(total=total, desc=f"eval at env step {env_step}", unit="env step", leave=False, disable=None, position=1) as bar:
        for i, (name, env) in enumerate(zip(run.task_names, run.eval_envs)):
            video = run.run_dir / "videos" / (f"step{env_step}_{name}.mp4" if run.multitask else f"step{env_step}.mp4")
            video, task = video if args.save_video and not final else None, i if run.multitask else None
            successes.append([])  # MyoSuite's success of each episode
            kwargs = dict(log=say, on_step=lambda: bar.update(args.action_repeat), successes=successes[-1])
            returns.append(tdmpc.evaluate(run.agent, env, args.eval_episodes, task, video, **kwargs))
    stop.in_eval = False
    logs.evaluation(env_step, returns, successes, final)


def next_multiple(env_step: int, every: int) -> int:
    """The first multiple of `every` after env_step: when the next evaluation or checkpoint is due."""
    return (env_step // every + 1) * every


class Stop:
    """Ctrl-C / SIGTERM. The first asks the loop to stop after the current agent step (or update, inside the pretraining
    burst): it keeps the partial episode, saves and exits 130. A second one, or one during an evaluation, stops at once;
    an abandoned evaluation leaves the agent as it was at the last episode end, so it is saved as it is."""

    def __init__(self):
        self.requested, self.in_eval = False, False
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self.handle)

    def handle(self, signum, frame):
        if self.requested or self.in_eval:
            raise KeyboardInterrupt
        self.requested = True


def say(line: str) -> None:
    """Print a line above the progress bar (plain print when there is none), flushed for logs and pipes."""
    tqdm.write(line)
    sys.stdout.flush()


# ---------------------------------------------------------------- the effective config and the run directory
def parse_args(argv: list[str]) -> tuple[Args, bool]:
    """The command line, parsed over the values its untyped flags take (so typed flags win): a resumed run's config.json,
    else the preset's settings and TD-MPC2's episodic mode for a task that can terminate. Returns the config and whether
    the preset was left to auto. The first parse, over the code's defaults, checks the flags and serves --help."""
    given = parse_cli(lambda: tyro.cli(Args, args=argv, prog="train.py"))
    default = saved_config(Path(given.resume)) if given.resume else new_run_defaults(given)
    args = parse_cli(lambda: tyro.cli(Args, args=argv, prog="train.py", default=default))
    try:
        args = dataclasses.replace(args, tasks=None if args.tasks is None else envs.expand_tasks(args.tasks))
    except ValueError as e:  # an unknown or repeated task, too few tasks
        raise UsageError(str(e)) from None
    if given.resume:
        check_resumed(args, default)
        return dataclasses.replace(args, run_dir=given.resume), False
    return dataclasses.replace(args, preset=default.preset), given.preset == "auto"  # the preset recorded resolved


def new_run_defaults(given: Args) -> Args:
    """A new run's defaults: the preset (auto: paper with CUDA, else small) and its settings; TD-MPC2's episodic mode for
    a task that can terminate."""
    preset = given.preset if given.preset != "auto" else "paper" if resolve_device(given.device).startswith("cuda") else "small"
    run, agent = PRESETS[preset]
    episodic = given.tasks is None and envs.can_terminate(given.task or "walker-run")
    return Args(preset=preset, **run, agent=tdmpc.AgentConfig(**agent, episodic=episodic))


def saved_config(run_dir: Path) -> Args:
    """The config.json of the run to resume (an AgentConfig field newer than the run at its default)."""
    if not (run_dir / "config.json").is_file() or not (run_dir / "checkpoint.pt").is_file():
        raise UsageError(f"--resume {run_dir}: no config.json and checkpoint.pt there; give a run directory of train.py")
    try:
        saved = json.loads((run_dir / "config.json").read_text())
        agent = tdmpc.agent_config(saved.get("agent", {}))  # a ValueError for a run of an option that has since been removed
    except ValueError as e:
        raise UsageError(f"--resume {run_dir}: {e}") from None
    return Args(**{k: v for k, v in saved.items() if k in Args.__dataclass_fields__ and k != "agent"}, agent=agent)


STRUCTURAL = "task tasks seed buffer_size seed_steps episode_length action_repeat preset".split()  # and all of AgentConfig


def check_resumed(args: Args, saved: Args) -> None:
    """A resumed run keeps what defines its experiment (STRUCTURAL): a flag typed with another value is a UsageError."""
    if args.tasks is not None and saved.tasks is None:
        raise UsageError(f"--resume {args.resume} holds a single-task run ({saved.task}), not a multi-task one: drop --tasks")
    if args.task is not None and saved.tasks is not None:
        raise UsageError(f"--resume {args.resume} holds a multi-task run on {envs.set_name(saved.tasks)}, not one --task")
    new, old = ({**{k: getattr(a, k) for k in STRUCTURAL}, **dataclasses.asdict(a.agent)} for a in (args, saved))
    if changed := [name for name in new if new[name] != old[name]]:
        flag, value = f"--{changed[0].replace('_', '-')} {old[changed[0]]}", new[changed[0]]
        raise UsageError(f"--resume {args.resume} holds a run with {flag}, not {value}: drop the flag or start a new run")


def prepare(args: Args) -> tuple[Args, Path, str]:
    """The effective config (the default task, the task's defaults), checked; the run name and directory."""
    try:
        if args.tasks is None:
            args = dataclasses.replace(args, task=args.task or "walker-run")  # the default task
            envs.check_task(args.task)
        elif gym := [t for t in args.tasks if envs.is_gym(t)]:
            raise UsageError(f"multi-task runs are DMC-only: {', '.join(gym)} is a Gymnasium task; train it with --task")
        args = with_task_defaults(args)
    except ValueError as e:  # an unknown task, a Gymnasium id that does not make
        raise UsageError(str(e)) from None
    check_args(args)
    run_name = f"{envs.set_name(args.tasks) if args.tasks else args.task}__{block_name(args.agent)}__s{args.seed}"
    run_dir = Path(args.run_dir or f"runs/{run_name}")
    if not args.resume and (run_dir / "checkpoint.pt").exists():
        raise UsageError(f"{run_dir} already holds a run: pass --resume {run_dir} to continue it, or choose another --run-dir")
    logs = [] if args.resume else [name for name in ("eval.csv", "train.csv") if (run_dir / name).is_file()]
    if logs:  # a finished run (a clone keeps no checkpoint.pt) or one that died before its first checkpoint
        fix = "choose another --run-dir, or delete it to start the run over (a new run would append to them)"
        raise UsageError(f"{run_dir} holds another run's {' and '.join(logs)} but no checkpoint.pt to resume: {fix}")
    return args, run_dir, run_name


def with_task_defaults(args: Args) -> Args:
    """The task's action repeat and episode length where not given; in multi-task training the task embedding size
    (TD-MPC2's: 96, and 64 for mt30 at model sizes 5-48)."""
    task, agent = (args.tasks or [args.task])[0], args.agent
    repeat = args.action_repeat or envs.default_action_repeat(task)
    length = args.episode_length or envs.default_episode_length(task, repeat)
    if args.tasks and agent.task_dim is None:
        mt30 = sorted(args.tasks) == sorted(envs.MT30) and agent.model_size >= 5
        agent = dataclasses.replace(agent, task_dim=64 if mt30 else 96)
    return dataclasses.replace(args, action_repeat=repeat, episode_length=length, agent=agent)


def check_args(args: Args) -> None:
    """The checks tyro cannot make: ranges and combinations of flags."""
    a = args.agent
    if args.task is not None and args.tasks is not None:
        raise UsageError(f"give --task (one task) or --tasks (several), not both (got --task {args.task} and --tasks)")
    expert_dim, latent_dim = a.widths()["expert"], a.widths()["latent"]  # Literal flags: tyro has checked them
    if latent_dim % a.simnorm_dim:
        raise UsageError(f"--latent-dim {latent_dim} must be a multiple of --simnorm-dim {a.simnorm_dim}")
    if a.dynamics != "mlp" and not 1 <= a.num_experts <= expert_dim:
        raise UsageError(f"--num-experts {a.num_experts} must be between 1 and the expert width {expert_dim} (or raise it)")
    positive = "horizon batch_size num_samples iterations num_elites lr gs_eps tau_start tau_end temperature min_std"
    checks = [(args, "steps eval_freq eval_episodes checkpoint_freq log_freq", "positive"), (args, "seed_steps", ">= 0")]
    checks += [(a, positive, "positive")]
    for config, names, bound in checks:
        for name in names.split():
            value = getattr(config, name)
            if value is not None and not (value > 0 if bound == "positive" else value >= 0):
                raise UsageError(f"--{name.replace('_', '-')} must be {bound} (got {value})")
    if not 0 <= a.num_pi_trajs <= a.num_samples - a.num_elites:
        got = f"{a.num_pi_trajs}, {a.num_samples}, {a.num_elites}"
        raise UsageError(f"need 0 <= --num-pi-trajs <= --num-samples - --num-elites (got {got})")
    limit = envs.default_episode_length((args.tasks or [args.task])[0], args.action_repeat)
    if not a.horizon < args.episode_length <= limit:
        raise UsageError(f"--episode-length {args.episode_length} must be between --horizon + 1 ({a.horizon + 1}) and {limit}")
    if args.track and importlib.util.find_spec("wandb") is None:
        raise UsageError("--track logs to Weights & Biases, which is not installed here: pip install wandb")
    if args.buffer_size is not None and args.buffer_size < args.steps:
        raise UsageError(f"--buffer-size {args.buffer_size} is smaller than --steps {args.steps} (it never overwrites)")


def lock_run_dir(run_dir: Path):
    """An exclusive flock on run_dir/.lock, so that two train.py processes never write one run; the kernel releases it
    when the process exits, kill -9 included. Returns the open file, which must stay referenced."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        f = open(run_dir / ".lock", "a+")
    except OSError as e:
        raise UsageError(f"cannot write to run directory {run_dir} ({e.strerror}): choose another --run-dir") from None
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        owner = f.read().strip() or "another process"
        raise UsageError(f"{run_dir} is in use by a running train.py ({owner}): wait for it to end or stop it") from None
    f.truncate(0)  # the owner, for the message above (appended: the file is opened a+)
    f.write(f"pid {os.getpid()} on {socket.gethostname()}")
    f.flush()
    return f


# ---------------------------------------------------------------- what a run is made of, and its outputs
class Run:
    """What a run is made of, set up once: seeding, device, environments (multi-task: padded to the largest observation
    and action), agent, replay buffer; and its checkpoint. The loop's counters (agent steps) live in main()."""

    def __init__(self, args: Args, run_dir: Path):
        self.args, self.run_dir, self.np_rng = args, run_dir, np.random.default_rng(args.seed)
        self.next_eval, self.saved_step = 0, None  # env step of the next evaluation (saved); agent step of the last save
        torch.manual_seed(args.seed)
        torch.set_num_threads(args.threads or torch.get_num_threads())
        device = resolve_device(args.device)
        if device.startswith("cuda"):  # TF32 matmuls, as official TD-MPC2 (the CPU is unaffected)
            torch.set_float32_matmul_precision("high")
        if warning := tdmpc.precision_warning(device, args.precision):
            print(warning, file=sys.stderr)
        if device == "cpu" and args.preset == "paper":
            print(NOTES["paper on a CPU"])
        cfg, self.task_names, self.multitask = args.agent, args.tasks or [args.task], args.tasks is not None
        self.train_envs = envs.make_envs(self.task_names, args.seed, args.episode_length, args.action_repeat)
        self.eval_envs = envs.make_envs(self.task_names, args.seed + 10_000, args.episode_length, args.action_repeat)
        obs_dim, action_dim = self.train_envs[0].obs_dim, self.train_envs[0].action_dim
        self.task_action_dims = [getattr(e, "env", e).action_dim for e in self.train_envs]  # the rest is padding
        self.myosuite = getattr(self.eval_envs[0], "myosuite", False)  # eval.csv gains a success column
        masks = [[1.0] * d + [0.0] * (action_dim - d) for d in self.task_action_dims]  # (num_tasks, action_dim)
        lengths = [e.episode_length for e in self.train_envs]  # per-task discounts
        self.total_steps = args.steps // args.action_repeat
        self.seed_steps = max(1000, 5 * max(lengths)) if args.seed_steps is None else args.seed_steps // args.action_repeat
        if args.seed_steps is None and args.tasks:  # whole rounds of the task cycle: as many random episodes of each task
            self.seed_steps = -(-self.seed_steps // sum(lengths)) * sum(lengths)
        capacity = (args.buffer_size or args.steps) // args.action_repeat + max(lengths)
        self.agent = tdmpc.TDMPC2(cfg, obs_dim, action_dim, len(self.task_names), masks, lengths, device, args.precision)
        self.buffer = tdmpc.ReplayBuffer(
            capacity, obs_dim, action_dim, cfg.horizon, max(lengths), args.seed, device, cfg.absorbing_terminals
        )
        if args.compile:
            self.agent.compile()
        m, count, names = self.agent.model, prism.count_parameters, self.task_names
        shown = ", ".join(names) if len(names) <= 4 else ", ".join(names[:3]) + ", ..."
        tasks = f"{envs.set_name(names)} ({shown}), obs {obs_dim}, action {action_dim}, task dim {cfg.task_dim}"
        print(f"{tasks if args.tasks else args.task} | {block_name(cfg)} | size {cfg.model_size} | {device} | {run_dir}")
        parts = {"encoder": m.encoder, "dynamics": m.dynamics, "reward": m.reward, "policy": m.pi, "Q ensemble": m.qs}
        sizes = ", ".join(f"{k} {count(v) / 1e6:.3f}M" for k, v in parts.items())
        replay = f"{self.buffer.nbytes / 1e6:.1f} MB for {capacity:,} transitions"
        seeding = f"{self.seed_steps * args.action_repeat} seed env steps"
        print(f"parameters: {sizes}, total {count(m) - count(m.target_qs):,}; replay buffer: {replay}; {seeding}")

    def save(self, step: int, episode: int, skipped: int) -> None:
        """checkpoint.pt at an episode end: agent, buffer, counters and every RNG state, so a resumed run is bit-identical."""
        env_rngs = [e.get_rng_state() for e in self.train_envs + self.eval_envs]
        rng = {"numpy": self.np_rng.bit_generator.state, "torch": torch.get_rng_state(), "env": env_rngs}
        if self.agent.device.type == "cuda":  # the planner's and the updates' draws on the GPU
            rng["cuda"] = torch.cuda.get_rng_state(self.agent.device)
        state = {"config": dataclasses.asdict(self.args), "agent": self.agent.state_dict(), "buffer": self.buffer.state_dict()}
        state |= {"rng": rng, "step": step, "next_eval": self.next_eval, "episode": episode, "skipped_updates": skipped}
        save_checkpoint(state, self.run_dir / "checkpoint.pt")
        self.saved_step = step

    def restore(self) -> tuple[int, int, int]:
        """Load checkpoint.pt (it must match the config): the counters (agent step, episode = the task cycle's position,
        skipped updates)."""
        ckpt = load_checkpoint(self.run_dir / "checkpoint.pt", config=dataclasses.asdict(self.args))
        self.agent.load_state_dict(ckpt["agent"])
        self.buffer.load_state_dict(ckpt["buffer"])
        self.np_rng.bit_generator.state = ckpt["rng"]["numpy"]
        torch.set_rng_state(ckpt["rng"]["torch"])
        if "cuda" in ckpt["rng"] and self.agent.device.type == "cuda":
            torch.cuda.set_rng_state(ckpt["rng"]["cuda"], self.agent.device)
        for env, state in zip(self.train_envs + self.eval_envs, ckpt["rng"]["env"], strict=True):
            env.set_rng_state(state)
        buffered = f"{self.buffer.num_steps} transitions in the buffer"
        print(f"resumed at env step {ckpt['step'] * self.args.action_repeat} (episode {ckpt['episode']}, {buffered})")
        self.next_eval = ckpt["next_eval"]
        return ckpt["step"], ckpt["episode"], ckpt["skipped_updates"]


class Logs:
    """The run's outputs: the progress bar, the console, eval.csv, eval_summary.csv (multi-task), train.csv and W&B; and
    the sums of the update metrics since the last train.csv row (detached tensors: read once per row, not per update)."""

    def __init__(self, run: Run, run_name: str, step: int):
        args, self.run, d = run.args, run, run.run_dir
        resumed_at = step * args.action_repeat if args.resume else None  # rows after it are written again
        before = None if resumed_at is None else resumed_at - 1  # the evaluation at the checkpoint's step comes after it
        columns = ["step", "reward", "seed"] + ["task"] * run.multitask + ["success"] * run.myosuite
        self.eval = CSVLog(d / "eval.csv", columns, before)
        if run.multitask:
            self.summary = CSVLog(d / "eval_summary.csv", ["step", "score", "seed", *run.task_names], before)
        gates = [f"gate_entropy/{t}" for t in run.task_names] if run.multitask and args.agent.dynamics != "mlp" else []
        self.train = CSVLog(d / "train.csv", TRAIN_FIELDS + gates, resumed_at)
        self.sums, self.count, self.last_step, self.last_time = {}, 0, step, time.time()
        self.wandb = importlib.import_module("wandb") if args.track else None  # an optional dependency
        if self.wandb:
            config = dataclasses.asdict(args)
            self.wandb.init(project=args.wandb_project, name=run_name, id=run_name, config=config, resume="allow")
        fmt = "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]"  # on a terminal only (disable=None)
        self.bar = tqdm(total=args.steps, initial=resumed_at or 0, disable=None, dynamic_ncols=True, bar_format=fmt)

    def add(self, metrics: dict) -> None:
        self.sums = {k: self.sums.get(k, 0.0) + v for k, v in metrics.items()}
        self.count += 1

    def episode_end(self, step: int, episode: int, i: int, ep_return: float, skipped: int) -> None:
        """The console line of an episode of task i, the bar's SPS and ETA (at the SPS since the last row) and, every
        --log-freq env steps, a train.csv row."""
        run, AR, now = self.run, self.run.args.action_repeat, time.time()
        sps = (step - self.last_step) * AR / max(now - self.last_time, 1e-9)
        clear = sps and self.last_step >= run.seed_steps  # a window past the seed phase and the pretraining burst
        eta = f"{(run.args.steps - step * AR) / sps / 3600:5.2f} h" if clear else "after pretraining"
        if (step - self.last_step) * AR >= run.args.log_freq or step >= run.total_steps:
            row = {"step": step * AR, "agent_step": step, "episode": episode, "episode_reward": f"{ep_return:.2f}"}
            if run.agent.latents is not None:  # the latest update's batch: an eigensolve per row, not per update
                row["latent_rank"] = f"{float(tdmpc.effective_rank(run.agent.latents)):.6g}"
            self.write_train(row | {"skipped_updates": skipped + skipped_on_device(run, step * AR), "sps": f"{sps:.2f}"})
            self.last_step, self.last_time = step, now
        self.bar.set_postfix_str(f"SPS {sps:.1f}, ETA {eta}", refresh=False)
        task = f" ({run.task_names[i]})" if run.multitask else ""
        progress = f"train step {step * AR:>8}/{run.args.steps} (agent {step}) | episode {episode}{task}"
        say(f"{progress} | return {ep_return:7.1f} | SPS {sps:5.1f} | ETA {eta}")

    def write_train(self, row: dict) -> None:
        """One train.csv row: the given fields, the metric means since the last row, the per-task gate entropies."""
        if "task_samples" in self.sums:  # per-task gate entropy: mean over that task's samples in the logged updates
            samples, entropy = self.sums["task_samples"].tolist(), self.sums["task_gate_entropy_sum"].tolist()
            row |= {f"gate_entropy/{t}": f"{h / n:.6g}" for t, h, n in zip(self.run.task_names, entropy, samples) if n}
        row |= {k: f"{float(v) / max(self.count, 1):.6g}" for k, v in self.sums.items() if not k.startswith("task_")}
        self.train.write(row)
        if self.wandb:
            self.wandb.log({f"train/{k}": float(v) for k, v in row.items() if k != "step"}, step=row["step"])
        self.sums, self.count = {}, 0

    def evaluation(self, env_step: int, returns: list[list[float]], successes: list[list[float]], final: bool) -> None:
        """An evaluation's rows (eval.csv: one per task; eval_summary.csv, multi-task), console line and W&B point."""
        run, means, end = self.run, [float(np.mean(r)) for r in returns], " (final)" if final else ""
        for name, mean, solved in zip(run.task_names, means, successes):
            row = {"step": env_step, "reward": f"{mean:.2f}", "seed": run.args.seed, "task": name}
            self.eval.write(row | {"success": f"{np.mean(solved):.3f}"})  # MyoSuite runs only have the column
        score = float(np.mean(means)) / envs.EPISODE_ENV_STEPS  # DMC returns are <= 1000
        if run.multitask:
            per_task = {t: f"{r:.2f}" for t, r in zip(run.task_names, means)}
            self.summary.write({"step": env_step, "score": f"{score:.4f}", "seed": run.args.seed, **per_task})
            shown = ", ".join(f"{t} {r:.0f}" for t, r in zip(run.task_names, means))
            say(f"eval  step {env_step:>8} | score {score:.3f}" + (f" | {shown}" if len(means) <= 8 else "") + end)
        else:
            success = f" | success {np.mean(successes[0]):.2f}" if run.myosuite else ""
            say(f"eval  step {env_step:>8} | return {means[0]:7.1f} +- {np.std(returns[0]):5.1f}{success}{end}")
        if self.wandb:
            per_task = {f"eval/episode_reward/{t}": r for t, r in zip(run.task_names, means)} if run.multitask else {}
            self.wandb.log({"eval/episode_reward": np.mean(means), "eval/score": score, **per_task}, step=env_step)

    def close(self) -> None:
        self.bar.close()
        if self.wandb:
            self.wandb.finish()
            self.wandb = None


class CSVLog:
    """Append-only CSV with a fixed header, flushed each row so a crash loses nothing already written. A resumed run
    first drops the rows after `keep_to` (env steps): the run logs them again. A file with more columns than `header`
    (an earlier version's) keeps its header, the dropped columns left empty."""

    def __init__(self, path: Path, header: list[str], keep_to: int | None = None):
        lines = path.read_text().splitlines(keepends=True) if path.is_file() else []
        old = lines[0].rstrip("\n").split(",") if lines else None
        if old is not None and not set(header) <= set(old):
            raise UsageError(f"{path} has the columns of another version of train.py: start a new run (another --run-dir)")
        if keep_to is not None and old is not None:
            path.write_text("".join(lines[:1] + [ln for ln in lines[1:] if int(ln.split(",", 1)[0]) <= keep_to]))
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=old or header, extrasaction="ignore")
        if old is None:
            self.writer.writeheader()

    def write(self, row: dict) -> None:
        self.writer.writerow(row)
        self.file.flush()


TRAIN_FIELDS = """step agent_step episode episode_reward sps skipped_updates consistency_loss reward_loss value_loss
pi_loss pi_entropy grad_norm q_scale tau latent_var latent_rank identity_ratio gate_entropy gate_routing ortho_error
expert_load_max reward_gate_entropy reward_gate_routing reward_expert_load_max termination_loss""".split()


# ---------------------------------------------------------------- checkpoint files
CHECKPOINT_VERSION = 1


class CheckpointError(Exception):
    """A checkpoint that cannot be used: missing, corrupted, from another version or another configuration."""


def save_checkpoint(state: dict, path: Path) -> None:
    """Atomic save: write a temporary file, fsync, rename over the old one. A kill at any moment leaves a valid file."""
    path, tmp = Path(path), Path(f"{path}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save({"version": CHECKPOINT_VERSION, **state}, f)
            f.flush()
            os.fsync(f.fileno())
    except OSError:  # disk full, quota, I/O error: the previous checkpoint is untouched
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)  # make the rename itself durable
    finally:
        os.close(directory)


def load_checkpoint(path: Path, config: dict | None = None, keys=("agent",)) -> dict:
    """Load with weights_only=True (a checkpoint cannot run code); given `config`, its AgentConfig and task must match it."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, not a torch file, unpickling refused: all mean "not a usable checkpoint"
        reason = f"{type(e).__name__}: {str(e).splitlines()[0][:120]}"
        raise CheckpointError(f"{path} is not a readable checkpoint ({reason})") from None
    if not isinstance(state, dict) or "version" not in state or any(k not in state for k in keys):
        raise CheckpointError(f"{path} is not a PRISM-WM checkpoint (written by train.py)")
    if state["version"] != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint version {state['version']}, this code reads {CHECKPOINT_VERSION}")
    if config is not None:  # compared as agent_config reads them: a field newer than the run is at its default
        agent = lambda c: dataclasses.asdict(tdmpc.agent_config(c.get("agent", {})))  # noqa: E731
        saved, wanted = ({"task": c.get("task"), "tasks": c.get("tasks"), **agent(c)} for c in (state.get("config", {}), config))
        if bad := [name for name in wanted if saved[name] != wanted[name]]:
            trained = f"{bad[0]}={saved[bad[0]]!r}, not {wanted[bad[0]]!r}"
            raise CheckpointError(f"{path} was trained with {trained}: use the run's config or a new run")
    return state


# ---------------------------------------------------------------- the command line
class UsageError(Exception):
    """A mistake on the command line of train.py or eval.py: printed as one line, exit code 2."""


def resolve_device(device: str) -> str:
    """--device: auto is CUDA when present, else the CPU; asking for CUDA without it is a UsageError."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"--device {device} asked for CUDA, which this torch build or machine lacks: use --device cpu")
    return device


def block_options(cfg: tdmpc.AgentConfig) -> list[str]:
    """The block's non-default settings as the run name spells them: ["log-residual"], [] for the defaults."""
    default = tdmpc.AgentConfig()
    return [f"{getattr(cfg, k)}-{k}" for k in ("residual", "mixture") if getattr(cfg, k) != getattr(default, k)]


def block_name(cfg: tdmpc.AgentConfig) -> str:
    """The run name's block part: 'mlp', 'prism-k4', 'moe-k2', plus the non-default options ('prism-k4-log-residual')."""
    return "mlp" if cfg.dynamics == "mlp" else "-".join([f"{cfg.dynamics}-k{cfg.num_experts}", *block_options(cfg)])


def parse_cli(parse):
    """Run a tyro parse; its boxed usage error (bad choice, bad value, unknown flag) becomes one line on stderr and exit
    code 2, as every other error of ours. --help is untouched (it goes to stdout)."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return parse()
    except SystemExit as e:
        text = captured.getvalue()
        lines = [line.strip().strip("│|╭╮╰╯").strip() for line in text.splitlines()[1:]]  # line 0: the box's title
        rules = [i for i, line in enumerate(lines) if line and set(line) <= {"─", "-"}]  # without borders, one under it
        start = 1 if rules and rules[0] == 0 else 0
        if e.code in (0, None) or not any(lines):
            sys.stderr.write(text)
            raise
        end = next((i for i in rules if i >= start + 1), len(lines))  # the message runs to the next rule
        meant = [line.split()[0] for i, line in enumerate(lines) if i > end and i not in rules and line.startswith("--")]
        meant = meant if "Perhaps you meant:" in lines else []
        hint = next((line for line in lines if line.startswith("For full helptext")), "")
        message = " ".join(filter(None, lines[start:end])) + (f"; perhaps you meant {', '.join(meant)}" if meant else "")
        print(f"error: {message}" + (f" ({hint[0].lower() + hint[1:]})" if hint else ""), file=sys.stderr)
        raise SystemExit(2) from None


def cli(argv: list[str]) -> int:
    """The command line: train, and turn the errors a user can fix into one line and an exit code."""
    try:
        main(*parse_args(argv))
        return 0
    except (UsageError, CheckpointError, tdmpc.NonFiniteError) as e:  # a NaN/inf: exit 3, the last checkpoint kept
        print(f"error: {e}", file=sys.stderr)
        return 3 if isinstance(e, tdmpc.NonFiniteError) else 2
    except OSError as e:
        if e.errno != errno.ENOSPC:
            raise
        fix = "the previous checkpoint is intact: free space and continue with --resume"
        print(f"error: disk full while writing the checkpoint or logs ({e.strerror}); {fix}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli(sys.argv[1:]))
