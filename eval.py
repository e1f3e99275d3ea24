"""Evaluation of PRISM-WM checkpoints and the paper's analyses.

    python eval.py returns --checkpoint runs/cartpole-swingup__prism-k4__s1/model.pt --episodes 10 --video ep.mp4
    python eval.py curves --runs runs/a runs/b --out results/curves.png
    python eval.py fidelity --checkpoints runs/a/model.pt runs/b/model.pt  # Fig. 8 / 10: open-loop fidelity vs H
    python eval.py gradients --checkpoints runs/a/model.pt runs/b/model.pt # §III-D: rollout Jacobians, policy grads
    python eval.py gating --checkpoints runs/a/model.pt --force 60 0 0      # Fig. 9, §III-C: push, gate-contact MI
    python eval.py tsne --checkpoints runs/mt30__prism-k4__s1/model.pt     # Fig. 3: gate weights by task
    python eval.py transfer --checkpoints runs/a/model.pt runs/b/model.pt  # Table I stand-in: shifted physics
    python eval.py speed --sizes 5 --dynamics mlp prism --num-experts 2 4 6 # Table II: plan latency, throughput, update

The analyses take model.pt (or checkpoint.pt) files of prism, moe and mlp runs and write a PNG and its numbers (CSV, JSON)
into --out (default: analysis/ next to the first). Episodes come from tdmpc.py's evaluate(): training and offline numbers
cannot drift apart. Order: load_agent(), shared helpers, per subcommand a dataclass (its --help) and a run_*, the CLI.
The offline probe of the world-model blocks on fixed episodes is bench/probe.py, which uses the helpers here.
"""

import csv
import functools
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import tyro
from scipy import stats  # comes with dm-control

import envs
import prism
import tdmpc
from train import CheckpointError, UsageError, block_options, load_checkpoint, parse_cli, resolve_device

PUBLISHED = Path(__file__).resolve().parent / "published"  # shipped with the repository (published/README.md)


def config_tasks(config: dict) -> list[str]:
    return config.get("tasks") or [config["task"]]


def make_eval_envs(config: dict, seed: int = 0, **physics) -> list:
    """Every task of a config at an evaluation seed (config seed + 20000 + seed; training's are + 0 and + 10000)."""
    eval_seed = config["seed"] + 20_000 + seed
    return envs.make_envs(config_tasks(config), eval_seed, config.get("episode_length"), config.get("action_repeat"), **physics)


def load_agent(checkpoint: Path, device: str = "cpu", seed: int = 0) -> tuple[tdmpc.TDMPC2, dict, list]:
    """The agent a checkpoint was trained with (built from the config inside it, its weights loaded), config, eval envs."""
    state = load_checkpoint(checkpoint)
    config = state["config"]
    try:
        cfg = tdmpc.agent_config(config["agent"])
    except ValueError as e:  # a run of a gate option that has since been removed
        raise CheckpointError(f"{checkpoint}: {e}") from None
    task_envs = make_eval_envs(config, seed)
    env, lengths = task_envs[0], [e.episode_length for e in task_envs]
    agent = tdmpc.TDMPC2(cfg, env.obs_dim, env.action_dim, len(task_envs), episode_lengths=lengths, device=device)
    agent.load_state_dict(state["agent"])  # with the multi-task action masks (a buffer of the model)
    return agent, config, task_envs


def describe_block(cfg: tdmpc.AgentConfig) -> str:
    """The block for a legend: 'mlp' or 'prism K=4, h=64' with its options that are not the default ('log residual')."""
    if cfg.dynamics == "mlp":
        return "mlp"
    options = "".join(f", {option.replace('-', ' ')}" for option in block_options(cfg))
    return f"{cfg.dynamics} K={cfg.num_experts}, h={cfg.widths()['expert']}{options}"


def label(config: dict, seed: bool = True) -> str:
    """The block and run of a stored config, e.g. 'prism K=4, h=64 (size 1, mlp_dim 128, s1)'."""
    a = config["agent"]
    width = f", mlp_dim {a['mlp_dim']}" if a.get("mlp_dim") else ""
    update = f", {a['policy_update']} policy" if a.get("policy_update", "tdmpc2") != "tdmpc2" else ""
    update += ", no mpc" if not a.get("mpc", True) else ""
    update += ", official terminal layout" if a.get("episodic") and not a.get("absorbing_terminals", True) else ""
    run = f", s{config['seed']}" if seed else ""
    try:
        block = describe_block(tdmpc.agent_config(a))
    except ValueError as e:  # a run of a gate option that has since been removed
        raise UsageError(str(e)) from None
    return f"{block} (size {a['model_size']}{width}{update}{run})"


@dataclass
class Analysis:
    checkpoints: list[Path]
    """model.pt (or checkpoint.pt) files written by train.py (prism, moe and mlp runs are compared in one figure)"""
    out: Path | None = None
    """output folder (default: analysis/ next to the first checkpoint)"""
    seed: int = 0
    """evaluation seed offset (environment and planner noise)"""
    device: str = "auto"
    """torch device (auto: CUDA if present)"""


@dataclass
class OneTask(Analysis):
    task: str | None = None
    """task of a multi-task checkpoint to analyse (default: its first task)"""


def load_all(cmd: Analysis) -> tuple[Path, list[tuple]]:
    """The output folder and per checkpoint (meta: its rows' first columns model, checkpoint, task; agent, config, eval
    envs, chosen_task of --task, the first task for tsne)."""
    device, loaded, labels = resolve_device(cmd.device), [], []
    for path in cmd.checkpoints:
        agent, config, task_envs = load_agent(path, device, cmd.seed)
        labels.append(label(config) if label(config) not in labels else f"{label(config)} #{len(labels) + 1}")
        i, task = chosen_task(config, getattr(cmd, "task", None))
        meta = {"model": labels[-1], "checkpoint": str(path), "task": config_tasks(config)[i]}
        loaded.append((meta, agent, config, task_envs, (i, task)))
    return Path(cmd.out or Path(cmd.checkpoints[0]).parent / "analysis"), loaded  # created by save_figure


def chosen_task(config: dict, task: str | None) -> tuple[int, int | None]:
    """Position of --task among a checkpoint's tasks (default: the first), and the task id its agent takes (None: single)."""
    tasks = config_tasks(config)
    if task is not None and task not in tasks:
        raise UsageError(f"--task {task} is not a task of this checkpoint; choose one of: {', '.join(tasks)}")
    i = 0 if task is None else tasks.index(task)
    return i, i if len(tasks) > 1 else None


def require_positive(cmd=None, *fields: str, **values) -> None:
    """A UsageError naming the first of cmd's `fields` (then of `values`, by keyword) that is not positive."""
    values = {name: getattr(cmd, name) for name in fields} | values
    if bad := [(name, value) for name, value in values.items() if not value > 0]:
        raise UsageError(f"--{bad[0][0].replace('_', '-')} must be positive (got {bad[0][1]})")


def recorded(agent: tdmpc.TDMPC2, env, episodes: int, task: int | None, seed: int, **kwargs) -> tuple[list[float], list]:
    """evaluate()'s returns and records (obs, action, reward, contacts of each episode), with the planner noise seeded."""
    torch.manual_seed(seed)
    return tdmpc.evaluate(agent, env, episodes, task=task, record=(record := []), **kwargs), record


def bootstrap_ci(x: np.ndarray, resamples: int = 1000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean of x (N, H) over its N rows and a 95% percentile-bootstrap CI (resampling rows): three (H,) arrays."""
    counts = np.random.default_rng(seed).multinomial(len(x), np.full(len(x), 1 / len(x)), size=resamples)  # (B, N)
    means = counts @ x / len(x)  # (B, H), one mean per resample
    return x.mean(0), np.percentile(means, 2.5, axis=0), np.percentile(means, 97.5, axis=0)


@torch.no_grad()
def gate_weights(agent: tdmpc.TDMPC2, obs: np.ndarray, action: np.ndarray, task: int | None = None, reward: bool = False):
    """Gate weights w (L, K) of the dynamics (or reward) block at the executed (z_t = encode(obs_t), a_t) of an episode."""
    m, dev = agent.model, agent.device
    task_t = None if task is None else torch.full((len(action),), task, device=dev)
    z, a = m.encode(torch.as_tensor(obs[:-1], device=dev), task_t), torch.as_tensor(action, device=dev)  # (L, latent)
    return (m.reward_logits if reward else m.next)(z, a, task_t, diagnostics=True)[1]["w"].cpu().numpy()


def mutual_information(x: np.ndarray, y: np.ndarray) -> float:
    """Plug-in mutual information I(x; y) = H(x) + H(y) - H(x, y) in bits of two discrete label arrays (L,)."""
    h = lambda *labels: stats.entropy(np.unique(np.stack(labels, 1), axis=0, return_counts=True)[1], base=2)  # noqa: E731
    return float(max(h(x) + h(y) - h(x, y), 0.0))


def mi_test(x: np.ndarray, y: np.ndarray, permutations: int, seed: int) -> dict:
    """MI with a shuffled-label baseline (y permuted): its mean and 95th percentile, and the permutation p-value."""
    rng = np.random.default_rng(seed)
    mi = mutual_information(x, y)
    shuffled = np.array([mutual_information(x, rng.permutation(y)) for _ in range(permutations)])
    p95, p_value = float(np.percentile(shuffled, 95)), float((1 + (shuffled >= mi).sum()) / (1 + permutations))
    return {"mi_bits": mi, "shuffled_mean": float(shuffled.mean()), "shuffled_p95": p95, "p_value": p_value}


def conditional_mi_test(x: np.ndarray, y: np.ndarray, strata: np.ndarray, permutations: int, seed: int) -> dict:
    """I(x; y | stratum) = sum_s p(s) I(x; y | s) in bits, against y shuffled within each stratum (which keeps what the
    strata explain and removes the rest): its 95th percentile and the permutation p-value."""
    rng, groups = np.random.default_rng(seed), [np.flatnonzero(strata == s) for s in np.unique(strata)]

    def cmi(labels):
        return sum(len(g) / len(x) * mutual_information(x[g], labels[g]) for g in groups)

    def shuffled():
        out = y.copy()
        for g in groups:
            out[g] = y[rng.permutation(g)]
        return out

    mi = cmi(y)
    null = np.array([cmi(shuffled()) for _ in range(permutations)])
    p_value = float((1 + (null >= mi).sum()) / (1 + permutations))
    return {"cmi_bits": mi, "cmi_shuffled_p95": float(np.percentile(null, 95)), "cmi_p_value": p_value}


def posture_strata(obs: np.ndarray, k: int = 4, seed: int = 0, iterations: int = 50) -> np.ndarray:
    """k-means clusters (L,) of standardised observations (L, O): coarse states, posture first (a fallen walker, an upright
    one), for any domain and from observations alone, so that the evaluation episodes and a replay buffer (which holds no
    physics state) are stratified alike. Lloyd's algorithm from k distinct observations drawn at random."""
    x = (obs - obs.mean(0)) / (obs.std(0) + 1e-6)
    rng = np.random.default_rng(seed)
    centres = x[rng.choice(len(x), size=min(k, len(x)), replace=False)]
    for _ in range(iterations):
        label = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        new = np.stack([x[label == j].mean(0) if (label == j).any() else centres[j] for j in range(len(centres))])
        if np.allclose(new, centres):
            break
        centres = new
    return label


def recovery_steps(x: np.ndarray, push_at: int, push_end: int, window: int, tolerance: float, settle: int) -> int | None:
    """Agent steps from the push end until x stays `settle` steps in mean +- tolerance std of the `window` before (or None)."""
    if len(x) < push_end:  # the episode terminated before the push ended: nothing to recover to
        return None
    ref = x[max(0, push_at - window) : push_at]
    inside = np.abs(x - ref.mean()) <= tolerance * ref.std() + 1e-6
    return next((t - push_end for t in range(push_end, len(x) - settle + 1) if inside[t : t + settle].all()), None)


def embed_2d(x: np.ndarray, seed: int = 0) -> tuple[np.ndarray, str]:
    """2-D embedding (N, 2) of the rows of x, and its name: sklearn's t-SNE if installed, else PCA by numpy SVD."""
    try:
        from sklearn.manifold import TSNE  # optional, not in requirements.txt
    except ImportError:
        centred = x - x.mean(0)
        points = centred @ np.linalg.svd(centred, full_matrices=False)[2][:2].T  # (N, <=2)
        return np.pad(points, ((0, 0), (0, 2 - points.shape[1]))), "PCA (numpy; sklearn is not installed)"
    return TSNE(2, perplexity=min(30.0, (len(x) - 1) / 3), init="pca", random_state=seed).fit_transform(x), "t-SNE (sklearn)"


def write_csv(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for row in rows for k in row)))
        writer.writeheader()
        writer.writerows({k: f"{v:.6g}" if isinstance(v, float) else v for k, v in row.items()} for row in rows)


def print_table(rows: list[dict], columns: list[str]) -> None:
    cells = [columns] + [[f"{r[c]:.4g}" if isinstance(r.get(c), float) else str(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]
    print("\n".join("  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells))


def pyplot():
    import matplotlib.pyplot as plt  # needed only for figures

    plt.switch_backend("Agg")  # files, no display
    return plt


def save_figure(fig, path: Path, note: str = "", y: float = 0.01) -> None:
    """Write fig to path: a light grid and a legend on every panel with lines and no legend yet, `note` as a footnote."""
    for ax in fig.axes:
        if ax.get_lines() and ax.get_legend() is None:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.text(0.01, y, note, fontsize=6, color="gray")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    pyplot().close(fig)


def band(ax, x, mean, lo, hi, alpha: float, **style) -> None:
    """A line and, unless lo is None, a band from lo to hi in its colour."""
    (line,) = ax.plot(x, mean, **style)
    if lo is not None:
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=alpha)


@dataclass
class Returns:
    """Evaluate a checkpoint: mean, std and per-episode returns, optionally an MP4 of the first episode."""

    checkpoint: Path  # model.pt (or checkpoint.pt) written by train.py
    episodes: int = 10  # evaluation episodes
    video: Path | None = None  # write an MP4 of the first episode here
    seed: int = 0  # evaluation seed offset (environment and planner noise)
    device: str = "auto"  # torch device (auto: CUDA if present)
    out: Path | None = None  # write the numbers as JSON here (default: returns.json next to the checkpoint)
    task: str | None = None  # task of a multi-task checkpoint to evaluate (default: its first task)


def run_returns(cmd: Returns) -> None:
    require_positive(episodes=cmd.episodes)
    agent, config, task_envs = load_agent(cmd.checkpoint, resolve_device(cmd.device), cmd.seed)
    i, task = chosen_task(config, cmd.task)
    returns = recorded(agent, task_envs[i], cmd.episodes, task, cmd.seed, video_path=cmd.video)[0]
    mean, std = float(np.mean(returns)), float(np.std(returns))
    result = {"task": config_tasks(config)[i], "dynamics": config["agent"]["dynamics"], "checkpoint": str(cmd.checkpoint)}
    result |= {"episodes": cmd.episodes, "mean": mean, "std": std, "returns": returns}
    out = cmd.out or Path(cmd.checkpoint).with_name("returns.json")
    out.write_text(json.dumps(result, indent=2) + "\n")
    video = f", video {cmd.video}" if cmd.video else ""
    print(f"{result['task']} ({result['dynamics']}): {mean:.1f} +- {std:.1f} over {cmd.episodes} episodes -> {out}{video}")


@dataclass
class Curves:
    """Learning curves (eval.csv) of runs: a panel per task with the published curves; multi-task: mean normalised score."""

    runs: list[Path]
    """run directories (each with eval.csv and config.json)"""
    out: Path = Path("results/curves.png")
    """output PNG"""
    group_seeds: bool = False
    """pool runs that differ only in seed: their mean, a 95% Student-t band, at the steps all have (also a CSV by --out)"""


def read_curve(path: Path, task: str | None = None, divide: int = 1, column: str = "reward") -> dict[int, list[float]]:
    """step -> `column` values (one per seed) of a step,reward,seed[,task] CSV: `task`'s rows if given, steps // divide."""
    curve: dict[int, list[float]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if task is None or row.get("task") == task:
                curve.setdefault(int(float(row["step"])) // divide, []).append(float(row[column]))
    return dict(sorted(curve.items()))


SCORE = "mean normalised score"  # the multi-task panel: the paper's 0-1 score against total env steps (eval_summary.csv)


def run_curve(run: Path, run_tasks: list[str], panel: str, grid: int = 1) -> dict[int, float]:
    """A run's {step: value} on a panel ({} if none): its mean return per env step on that task, or eval_summary's score;
    steps floored to multiples of grid (an evaluation waits for the episode to end, so with terminations seeds differ)."""
    if panel == SCORE:
        summary = run / "eval_summary.csv"
        scored = len(run_tasks) > 1 and summary.is_file()
        return {s: v[0] for s, v in read_curve(summary, column="score").items()} if scored else {}
    if panel not in run_tasks:
        return {}
    column = "success" if panel in envs.MYOSUITE else "reward"  # MyoSuite: TD-MPC2's success rate
    curve = {}
    for step, values in read_curve(run / "eval.csv", panel if len(run_tasks) > 1 else None, len(run_tasks), column).items():
        curve.setdefault(step // grid * grid, []).extend(values)
    return {s: float(np.mean(v)) for s, v in curve.items()}


def plot_panel(ax, panel: str, runs: list, cmd: Curves, multitask: bool) -> list[dict]:
    """One panel: each run's curve (--group-seeds: a label's mean at the --eval-freq steps all its runs have, 95% Student-t
    interval, as a bootstrap of 2-5 seeds is far too narrow), the published curves up to the longest run; CSV rows."""
    curves, table, extremes = {}, [], []  # (label, number of tasks, run or None when pooled) -> one {step: value} per run
    for name, run_tasks, run, eval_freq in runs:
        grid = eval_freq if cmd.group_seeds and len(run_tasks) == 1 else 1
        if curve := run_curve(run, run_tasks, panel, grid):
            curves.setdefault((name, len(run_tasks), None if cmd.group_seeds else run), []).append(curve)
    for (name, num_tasks, _), seeds in curves.items():
        steps = sorted(set.intersection(*(set(c) for c in seeds)))
        x = np.array([[c[s] for s in steps] for c in seeds])  # (seeds, steps)
        extremes += [x.min(), x.max()] if x.size else []  # a Gymnasium panel's y range: the seeds', not the intervals'
        half = stats.t.ppf(0.975, len(x) - 1) * x.std(0, ddof=1) / np.sqrt(len(x)) if len(x) > 1 else 0.0
        mean, lo, hi = x.mean(0), x.mean(0) - half, x.mean(0) + half  # (steps,) each
        legend = name + (f", {num_tasks} tasks" if panel == SCORE else "")
        legend += f", {len(seeds)} seed{'s' if len(seeds) > 1 else ''}" if cmd.group_seeds else ""
        band(ax, steps, mean, lo if len(seeds) > 1 else None, hi, 0.15, marker="o", ms=3, label=legend)
        points, n = zip(steps, mean, lo, hi), len(seeds)
        table += [{"task": panel, "run": name, "step": s, "seeds": n, "mean": m, "lo": a, "hi": b} for s, m, a, b in points]
    if panel == SCORE:
        ax.set(xlabel="environment steps (all tasks)", ylabel="mean of return / 1000", title=panel, ylim=(0, 1))
        return table
    max_step = max((row["step"] for row in table), default=0) or 100_000
    myo = panel in envs.MYOSUITE  # published as myo-hand-{task}.csv, success rates
    published, column = (f"myo-hand-{panel[4:]}", "success") if myo else (panel, "reward")
    for algo in ("tdmpc2", "tdmpc", "sac", "dreamerv3"):
        if (path := PUBLISHED / algo / f"{published}.csv").is_file():
            curve = {s: v for s, v in read_curve(path, column=column).items() if s <= max(max_step, 100_000)}
            mean, std = np.array([np.mean(v) for v in curve.values()]), np.array([np.std(v) for v in curve.values()])
            seeds = max(len(v) for v in curve.values())  # a point may lack some seeds (dreamerv3 at step 0)
            legend = f"{algo} (published, {seeds} seed{'s' if seeds > 1 else ''})"
            band(ax, list(curve), mean, mean - std, mean + std, 0.1, ls="--", lw=1, label=legend)
    xlabel = "environment steps on this task" if multitask else "environment steps"
    low, high = (min(extremes), max(extremes)) if extremes else (0.0, 1.0)
    pad = (high - low) / 20 or 1.0  # Gymnasium returns are unbounded, DMC's within 0-1000, MyoSuite's success 0-1
    ylim = (0, 1) if myo else (low - pad, high + pad) if envs.is_gym(panel) else (0, envs.EPISODE_ENV_STEPS)
    ax.set(xlabel=xlabel, ylabel="success rate" if myo else "episode return", title=panel, xlim=(0, max_step * 1.02), ylim=ylim)
    return table


def run_curves(cmd: Curves) -> None:
    runs = []  # (label, tasks, run directory, --eval-freq)
    for run in map(Path, cmd.runs):
        if not (run / "eval.csv").is_file() or not (run / "config.json").is_file():
            raise UsageError(f"{run} has no eval.csv and config.json: give run directories written by train.py")
        config = json.loads((run / "config.json").read_text())
        runs.append((label(config, seed=not cmd.group_seeds), config_tasks(config), run, config["eval_freq"]))
    multitask = any(len(ts) > 1 for _, ts, _, _ in runs)
    panels = list(dict.fromkeys(t for _, ts, _, _ in runs for t in ts)) + ([SCORE] if multitask else [])  # every run's tasks
    cols, rows = min(len(panels), 4), -(-len(panels) // min(len(panels), 4))
    fig, axes = pyplot().subplots(rows, cols, figsize=(max(6 * cols, 10), 4 * rows), squeeze=False)
    table = [row for ax, panel in zip(axes.flat, panels) for row in plot_panel(ax, panel, runs, cmd, multitask)]
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    ours = "; ours: mean over seeds and 95% Student-t interval" if cmd.group_seeds else ""
    save_figure(fig, cmd.out, f"published: TD-MPC2 repository results (nicklashansen/tdmpc2){ours}")
    if cmd.group_seeds:
        write_csv(cmd.out.with_suffix(".csv"), table)
    print(f"wrote {cmd.out}" + (f" and {cmd.out.with_suffix('.csv')}" if cmd.group_seeds else ""))


@dataclass
class Fidelity(OneTask):
    """Paper Fig. 8 / 10: open-loop latent and reward fidelity vs horizon H, from every step of held-out episodes."""

    episodes: int = 3
    """held-out episodes collected by the agent (planner in eval mode, evaluation seed; not the training buffer)"""
    max_horizon: int = 30
    """longest open-loop horizon H (agent steps)"""
    shared_episodes: bool = False
    """score every model on the first checkpoint's agent's episodes, the same states for all (default: its own agent's)"""


@torch.no_grad()
def open_loop_fidelity(agent: tdmpc.TDMPC2, trajectory: dict, max_horizon: int, task: int | None) -> dict[str, np.ndarray]:
    """From z = encode(obs_t) at every start t, roll the world model open-loop with the recorded actions; at each H,
    compare z_hat_H with encode(obs_{t+H}) and r_hat (at z_hat_{H-1}, a_{t+H-1}) with the env reward r_{t+H-1}.
    Returns (starts, H) arrays: cosine similarity, latent MSE, reward fidelity exp(-|r_hat - r|)."""
    m, dev = agent.model, agent.device
    obs, action, reward = (torch.as_tensor(trajectory[k], device=dev) for k in ("obs", "action", "reward"))
    starts = torch.arange(len(action) - max_horizon + 1, device=dev)  # (N,)
    task_obs, task_t = (None, None) if task is None else (torch.full((n,), task, device=dev) for n in (len(obs), len(starts)))
    z_true = m.encode(obs, task_obs)  # (L+1, latent)
    z, out = z_true[starts], {"cosine": [], "mse": [], "reward_fidelity": []}
    for h in range(max_horizon):
        a, target = action[starts + h], z_true[starts + h + 1]  # (N, A), (N, latent)
        r_hat = tdmpc.two_hot_inv(m.reward_logits(z, a, task_t), *m.bins).squeeze(-1)  # (N,)
        z = m.next(z, a, task_t)  # z_hat_{h+1}
        out["cosine"].append(torch.cosine_similarity(z, target, dim=-1))
        out["mse"].append((z - target).pow(2).mean(-1))
        out["reward_fidelity"].append(torch.exp(-(r_hat - reward[starts + h]).abs()))
    return {k: torch.stack(v, 1).cpu().numpy() for k, v in out.items()}


def run_fidelity(cmd: Fidelity) -> None:
    require_positive(episodes=cmd.episodes, max_horizon=cmd.max_horizon)
    out, loaded = load_all(cmd)
    fig, axes = pyplot().subplots(1, 2, figsize=(10, 4))
    rows, trajectories = [], []
    for meta, agent, config, task_envs, (i, task) in loaded:
        if cmd.max_horizon >= (length := task_envs[i].episode_length):
            raise UsageError(f"--max-horizon {cmd.max_horizon} must be shorter than an episode ({length} agent steps)")
        if not (cmd.shared_episodes and trajectories):  # else the first agent's episodes
            trajectories = recorded(agent, task_envs[i], cmd.episodes, task, cmd.seed)[1]
        elif [trajectories[0][k].shape[-1] for k in ("obs", "action")] != [task_envs[i].obs_dim, task_envs[i].action_dim]:
            raise UsageError(f"--shared-episodes: {meta['checkpoint']} has other observation or action sizes than the first")
        parts = [open_loop_fidelity(agent, tr, cmd.max_horizon, task) for tr in trajectories]
        ci = {k: bootstrap_ci(np.concatenate([p[k] for p in parts])) for k in parts[0]}  # k -> (mean, lo, hi), each (H,)
        for h in range(cmd.max_horizon):
            values = {f"{k}{s}": float(v[h]) for k, vs in ci.items() for s, v in zip(("", "_lo", "_hi"), vs)}
            rows.append(meta | {"H": h + 1, "starts": sum(len(p["mse"]) for p in parts)} | values)
        for ax, k in zip(axes, ("cosine", "reward_fidelity")):
            band(ax, np.arange(1, cmd.max_horizon + 1), *ci[k], 0.2, label=meta["model"])
    for ax, ylabel in zip(axes, ("latent cosine similarity", "reward fidelity exp(-|r_hat - r|)")):
        ax.set(xlabel="open-loop horizon H (agent steps)", ylabel=ylabel)
    fig.suptitle(", ".join(sorted({r["task"] for r in rows})), fontsize=9)
    whose = "the first model's agent, shared by all" if cmd.shared_episodes else "each model's own agent"
    note = f"mean and 95% bootstrap CI over the start points of {cmd.episodes} held-out episodes of {whose}"
    save_figure(fig, out / "fidelity.png", note)
    write_csv(out / "fidelity.csv", rows)
    shown = [r for r in rows if r["H"] in {1, 5, 10, 20, 30, cmd.max_horizon}]
    print_table(shown, ["model", "H", "cosine", "cosine_lo", "cosine_hi", "mse", "reward_fidelity", "reward_fidelity_lo"])
    print(f"wrote {out / 'fidelity.png'}, {out / 'fidelity.csv'}")


@dataclass
class Gradients(OneTask):
    """Paper §III-D: along imagined policy rollouts, the singular values of the dynamics Jacobian dz_j+1/dz_j (actions
    held) and of their product, and the norm and across-minibatch variance of Algorithm 1's policy gradient."""

    episodes: int = 1
    """episodes collected by the agent (planner, eval mode) whose encoded observations are the start states"""
    horizon: int = 10
    """imagined rollout length H (agent steps)"""
    starts: int = 128
    """start states for the Jacobians, evenly spaced over the episodes' steps"""
    minibatches: int = 16
    """minibatches of start states for the policy-gradient variance"""
    batch_size: int = 32
    """start states per minibatch"""


@torch.no_grad()  # torch.func's jacrev differentiates all the same: a function transform ignores an outer no_grad
def dynamics_jacobians(agent: tdmpc.TDMPC2, z: torch.Tensor, horizon: int, task: int | None) -> torch.Tensor:
    """Roll pi's mean action through the model from z (N, L); returns dz_j+1/dz_j at fixed a_j, (H, N, L, L)."""
    m, jacobians = agent.model, []
    task_t = None if task is None else torch.tensor([task], device=z.device)
    task_n = None if task is None else task_t.expand(len(z))
    step = lambda z1, a1: m.next(z1[None], a1[None], task_t)[0]  # noqa: E731  (L,), (A,) -> (L,)
    for _ in range(horizon):
        a = m.policy(z, task_n)[1]  # tanh(mean), (N, A)
        jacobians.append(torch.func.vmap(torch.func.jacrev(step))(z, a))
        z = m.next(z, a, task_n)
    return torch.stack(jacobians)


def policy_gradients(agent: tdmpc.TDMPC2, z: torch.Tensor, minibatches: int, batch_size: int, task: int | None):
    """Algorithm 1's policy gradient on random minibatches of the start states z (N, L): (minibatches, policy parameters)."""
    params, grads, generator = list(agent.model.pi.parameters()), [], torch.Generator().manual_seed(0)
    for _ in range(minibatches):
        z0 = z[torch.randint(len(z), (batch_size,), generator=generator)]
        task_t = None if task is None else torch.full((batch_size,), task, device=z.device)
        q, entropy, _ = agent.imagine(z0, task_t)
        loss = -(q / agent.scale.value + agent.cfg.entropy_coef * entropy).mean()
        grads.append(torch.cat([g.flatten() for g in torch.autograd.grad(loss, params)]))
    return torch.stack(grads)


def run_gradients(cmd: Gradients) -> None:
    require_positive(cmd, "episodes", "horizon", "starts", "minibatches", "batch_size")
    out, loaded = load_all(cmd)
    (fig, ax), rows, summary = pyplot().subplots(figsize=(9, 4.5)), [], []
    for meta, agent, config, task_envs, (i, task) in loaded:
        obs = np.concatenate([tr["obs"] for tr in recorded(agent, task_envs[i], cmd.episodes, task, cmd.seed)[1]])
        obs = torch.as_tensor(obs, device=agent.device)
        with torch.no_grad():
            z = agent.model.encode(obs, None if task is None else torch.full((len(obs),), task, device=agent.device))
        jac = dynamics_jacobians(agent, z[torch.linspace(0, len(z) - 1, cmd.starts).long()], cmd.horizon, task)
        rank = z.shape[-1] - z.shape[-1] // agent.cfg.simnorm_dim  # SimNorm: one null direction per simplex
        s = torch.linalg.svdvals(jac)[..., :rank]  # (H, N, rank)
        product = functools.reduce(lambda dz, step: step @ dz, jac)  # dz_H/dz_0 at fixed actions, (N, L, L)
        log_cond = (s[:, :, 0] / s[:, :, -1].clamp_min(1e-12)).log10().median(1).values  # (H,), median over start states
        sigma = s[:, :, [0, -1]].median(1).values  # (H, 2): the largest and the smallest, median over start states
        per_step = {"sigma_max": sigma[:, 0], "sigma_min": sigma[:, 1], "log10_condition": log_cond}
        rows += [meta | {"j": j} | {k: float(v[j]) for k, v in per_step.items()} for j in range(cmd.horizon)]
        agent.cfg = replace(agent.cfg, horizon=cmd.horizon)
        g = policy_gradients(agent, z, cmd.minibatches, cmd.batch_size, task)
        mean = g.mean(0)
        variance = float((g - mean).pow(2).sum(-1).mean() / mean.pow(2).sum().clamp_min(1e-30))  # relative to |mean|^2
        norm, sigma_product = float(g.norm(dim=-1).mean()), float(torch.linalg.matrix_norm(product, ord=2).median())
        r = meta | {"H": cmd.horizon, "grad_norm": norm, "grad_relative_variance": variance, "product_sigma_max": sigma_product}
        summary.append(r | {"log10_condition": float(np.median(log_cond.tolist()))})
        # the Jacobian's condition number along the rollout, the summaries in the legend
        legend = f"{r['model']}: sigma_max(dz_H/dz_0) {r['product_sigma_max']:.3g}, grad var {r['grad_relative_variance']:.3g}"
        ax.plot(range(cmd.horizon), log_cond.tolist(), marker="o", label=legend)
    ax.set(xlabel="imagined step j", ylabel="log10 condition number of dz_j+1/dz_j (median)")
    note = f"H = {cmd.horizon}: sigma_max of dz_H/dz_0 (median), gradient variance / squared mean norm; {cmd.starts} start "
    save_figure(fig, out / "gradients.png", note + f"states, {cmd.minibatches} minibatches of {cmd.batch_size}")
    write_csv(out / "gradients.csv", rows)
    write_csv(out / "gradients_summary.csv", summary)
    print_table(summary, ["model", "H", "log10_condition", "product_sigma_max", "grad_norm", "grad_relative_variance"])
    print(f"wrote {out / 'gradients.png'}, {out / 'gradients.csv'}, {out / 'gradients_summary.csv'}")


@dataclass
class Gating(OneTask):
    """Paper Fig. 9 and §III-C: gate weights and entropy under a push, recovery times, gate-contact mutual information, also
    within posture strata (k-means clusters of the observations), and the gate's MI with those strata."""

    push_at: int = 200
    """agent step at which the push starts"""
    push_steps: int = 10
    """agent steps the push lasts"""
    force: tuple[float, float, float] = (60.0, 0.0, 0.0)
    """world-frame force (N) on the root body; walker, cheetah, hopper are planar (x-z): +x pushes forwards, -x backwards"""
    window: int = 50
    """agent steps before the push (and after it) over which the pre-push mean and band (and the 'after' mean) are taken"""
    tolerance: float = 2.0
    """recovery band half-width, in standard deviations of the pre-push window"""
    settle: int = 10
    """consecutive agent steps inside the band that count as recovered"""
    permutations: int = 200
    """shuffled-contact permutations of the MI baseline"""
    strata: int = 4
    """posture strata of the MI within posture: k-means clusters of the episode's observations (posture_strata)"""


def gating_result(cmd: Gating, meta: dict, agent: tdmpc.TDMPC2, config: dict, task_envs: list, chosen: tuple) -> dict:
    """One checkpoint's entry of gating.json, with per_step: the reward, gate weights w (L, K), entropy (L,) and contacts
    of its unpushed and pushed episodes (same env seed and planner noise: they agree until the push)."""
    (i, task), end, runs = chosen, cmd.push_at + cmd.push_steps, {}
    env = task_envs[i]
    if end + cmd.settle > env.episode_length:
        raise UsageError(f"--push-at + --push-steps + --settle must fit in an episode ({env.episode_length} agent steps)")
    for kind, push in (("unpushed", None), ("pushed", (cmd.push_at, cmd.push_steps, np.array(cmd.force)))):
        returns, (record,) = recorded(agent, make_eval_envs(config, cmd.seed)[i], 1, task, cmd.seed, push=push)
        w = gate_weights(agent, record["obs"], record["action"], task)  # (L, K)
        runs[kind] = {"return": returns[0], "w": w, "entropy": prism.gate_entropy(torch.from_numpy(w)).numpy(), **record}
    p, u = runs["pushed"], runs["unpushed"]
    if len(p["reward"]) < end + cmd.window:  # an episode that terminated early (Gymnasium's Hopper falls)
        fix = f"{len(p['reward'])} agent steps: lower --push-at (and --window) for this task"
        print(f"note: {meta['model']}'s pushed episode ends before the push's window, at {fix}", file=sys.stderr)
    dt = env.seconds_per_step
    r = meta | {"force_N": list(cmd.force), "push_at": cmd.push_at, "push_steps": cmd.push_steps, "seconds_per_step": dt}
    r |= {"return_unpushed": u["return"], "return_pushed": p["return"], "return_lost": u["return"] - p["return"]}
    before, after = slice(max(0, cmd.push_at - cmd.window), cmd.push_at), slice(end, end + cmd.window)
    windows = {"before": before, "during": slice(cmd.push_at, end), "after": after}
    mean = lambda x: float(x.mean()) if len(x) else None  # noqa: E731  (None: the episode ended before the window)
    r |= {f"entropy_{k}": mean(p["entropy"][window]) for k, window in windows.items()}
    w = torch.from_numpy(u["w"])  # the unpushed episode: mean entropy, largest load, routing information over its steps
    r |= {"entropy_episode": float(u["entropy"].mean()), "load_max": float(w.mean(0).max())}
    r["routing"] = float(prism.routing_information(w))
    for k in ("entropy", "reward"):
        steps = recovery_steps(p[k], cmd.push_at, end, cmd.window, cmd.tolerance, cmd.settle)
        r[f"{k}_recovery_steps"], r[f"{k}_recovery_s"] = steps, None if steps is None else steps * dt
    contacts = u["contacts"]  # MI on the unpushed episode: the undisturbed gait
    r["contact_names"] = env.contact_names
    if contacts.shape[1]:
        pattern = (contacts * (1 << np.arange(contacts.shape[1]))).sum(1)  # (L,) contact vector as one integer
        r["mi_argmax"] = mi_test(u["w"].argmax(1), pattern, cmd.permutations, cmd.seed)
        strata = posture_strata(u["obs"][:-1], cmd.strata, cmd.seed)  # MI within posture clusters, and what they carry
        r["mi_within_posture"] = conditional_mi_test(u["w"].argmax(1), pattern, strata, cmd.permutations, cmd.seed)
        r["posture_mi_bits"] = mutual_information(u["w"].argmax(1), strata)
    return r | {"per_step": {kind: {k: run[k] for k in ("reward", "entropy", "w", "contacts")} for kind, run in runs.items()}}


def run_gating(cmd: Gating) -> None:
    require_positive(cmd, "push_steps", "window", "tolerance", "settle", "permutations")
    if cmd.push_at < 2:
        raise UsageError(f"--push-at must be at least 2 (got {cmd.push_at}): the band needs steps before the push")
    out, loaded = load_all(cmd)
    for meta, _, config, *_ in loaded:
        if config["agent"]["dynamics"] == "mlp":
            print(f"{meta['model']} ({meta['checkpoint']}): mlp dynamics have no gate; skipped")
    if not (loaded := [entry for entry in loaded if entry[2]["agent"]["dynamics"] != "mlp"]):
        raise UsageError("only mlp checkpoints given: the gate exists only in prism and moe dynamics")
    results = [gating_result(cmd, *entry) for entry in loaded]
    fig, axes = pyplot().subplots(3, len(loaded), figsize=(5 * len(loaded), 7), squeeze=False, sharex=True)
    for (ax_w, ax_h, ax_c), r in zip(axes.T, results):  # a column per model: pushed w, both entropies, pushed contacts
        p, u, names = r["per_step"]["pushed"], r["per_step"]["unpushed"], r["contact_names"]
        ax_w.stackplot(np.arange(len(p["w"])), p["w"].T, labels=[f"w{k + 1}" for k in range(p["w"].shape[1])])
        ax_w.set(ylabel="gate weights w (pushed)", title=r["model"], ylim=(0, 1))
        ax_w.legend(fontsize=6, loc="upper right")
        ax_h.plot(p["entropy"], label="pushed")
        ax_h.plot(u["entropy"], ls="--", lw=0.8, label="unpushed")
        ax_h.set(ylabel="gate entropy H(w) (nats)")
        if names:
            ax_c.imshow(p["contacts"].T, aspect="auto", cmap="Greys", extent=(0, len(p["w"]), len(names), 0))
        ylabel = "contacts (pushed)" if names else "no contact readout for this domain"
        ax_c.set(yticks=np.arange(len(names)) + 0.5, yticklabels=names, xlabel="agent step", ylabel=ylabel)
    for ax in axes.flat:
        ax.axvspan(cmd.push_at, cmd.push_at + cmd.push_steps, color="red", alpha=0.2)
    save_figure(fig, out / "gating.png", f"shaded: push of {tuple(cmd.force)} N on the root body", y=0.005)
    (out / "gating.json").write_text(json.dumps(results, indent=1, default=lambda x: x.tolist()) + "\n")
    columns = ["model", "entropy_episode", "load_max", "routing", "entropy_before", "entropy_during", "entropy_after"]
    columns += ["return_lost", "entropy_recovery_s", "reward_recovery_s", "mi_bits", "shuffled_p95", "cmi_bits"]
    columns += ["cmi_shuffled_p95", "posture_mi_bits"]
    print_table([r | r.get("mi_argmax", {}) | r.get("mi_within_posture", {}) for r in results], columns)
    print(f"wrote {out / 'gating.png'}, {out / 'gating.json'} (entropy in nats, MI in bits, recovery from the push end)")


@dataclass
class Tsne(Analysis):
    """Paper Fig. 3: 2-D embedding of the dynamics gate weights of a multi-task checkpoint, coloured by task, and the MI
    (bits) of the task with the argmax expert against 200 shuffles: t-SNE draws clusters out of differences of 0.01."""

    episodes: int = 1
    """episodes per task"""
    points_per_task: int = 200
    """gate-weight samples per task (evenly spaced steps) in the embedding"""


def run_tsne(cmd: Tsne) -> None:
    require_positive(cmd, "episodes", "points_per_task")
    out, loaded = load_all(cmd)
    if bad := [m["checkpoint"] for m, _, c, task_envs, _ in loaded if len(task_envs) < 2 or c["agent"]["dynamics"] == "mlp"]:
        raise UsageError(f"{bad[0]} is a single-task or mlp checkpoint: tsne needs a multi-task prism/moe run")
    fig, axes = pyplot().subplots(1, len(loaded), figsize=(6 * len(loaded), 5), squeeze=False)
    rows = []
    for ax, (meta, agent, config, task_envs, _) in zip(axes[0], loaded):
        weights, tasks = [], config_tasks(config)
        for i, env in enumerate(task_envs):
            record = recorded(agent, env, cmd.episodes, i, cmd.seed)[1]
            w = np.concatenate([gate_weights(agent, tr["obs"], tr["action"], i) for tr in record])  # (steps, K)
            weights.append(w[np.linspace(0, len(w) - 1, min(cmd.points_per_task, len(w))).astype(int)])
        weights, index = np.concatenate(weights), np.repeat(np.arange(len(tasks)), [len(w) for w in weights])
        (points, method), mi = embed_2d(weights, cmd.seed), mi_test(index, weights.argmax(1), 200, cmd.seed)
        colours = pyplot().get_cmap("tab20" if len(tasks) > 10 else "tab10")
        for i, task in enumerate(tasks):
            ax.scatter(*points[index == i].T, s=4, color=colours(i % colours.N), label=task)
        ax.set(title=f"{meta['model']}\n{method}; MI(task; argmax) {mi['mi_bits']:.3f} bits", xticks=[], yticks=[])
        ax.legend(fontsize=5, markerscale=2, ncol=2)
        task_mi = {"method": method, "task_mi_bits": mi["mi_bits"], "task_mi_shuffled_p95": mi["shuffled_p95"]}
        for i, (x, y), w in zip(index, points.tolist(), weights.tolist()):
            rows.append(meta | {"task": tasks[i], "x": x, "y": y} | task_mi | {f"w{k}": v for k, v in enumerate(w)})
    save_figure(fig, out / "tsne.png")
    write_csv(out / "tsne.csv", rows)
    print(f"embedding: {rows[0]['method']}; {len(rows)} points; MI(task; argmax), shuffled p95 -> {out / 'tsne.csv'}")


@dataclass
class Transfer(OneTask):
    """Zero-shot transfer to shifted physics (stands in for the paper's Table I): source and target returns, drop, success."""

    episodes: int = 5
    """episodes per condition"""
    friction_scale: list[float] = field(default_factory=lambda: [0.5, 2.0])
    """friction multipliers, one target each"""
    mass_scale: list[float] = field(default_factory=lambda: [1.2])
    """mass (and inertia) multipliers, one target each"""
    solref: tuple[float, float] | None = (0.05, 1.0)
    """contact solref (timeconst dampratio) of one more target; DMC's is 0.02 1, a larger timeconst is softer"""
    success_frac: float = 0.8
    """an episode succeeds if its return >= success_frac x the source mean return"""


def run_transfer(cmd: Transfer) -> None:
    scales = {"friction_scale": min(cmd.friction_scale, default=1), "mass_scale": min(cmd.mass_scale, default=1)}
    require_positive(cmd, "episodes", "success_frac", **scales)
    shifts = {"source": {}} | {f"friction x{f:g}": {"friction_scale": f} for f in cmd.friction_scale}
    shifts |= {f"mass x{m:g}": {"mass_scale": m} for m in cmd.mass_scale}
    shifts |= {f"solref {' '.join(map(str, cmd.solref))}": {"solref": cmd.solref}} if cmd.solref else {}
    out, loaded = load_all(cmd)
    rows = []
    for meta, agent, config, _, (i, task) in loaded:
        returns = {}
        for shift, physics in shifts.items():
            env = make_eval_envs(config, cmd.seed, **physics)[i]
            returns[shift] = np.array(recorded(agent, env, cmd.episodes, task, cmd.seed)[0])
        source = returns["source"]
        of_source = {"episodes": cmd.episodes, "source_mean": float(source.mean()), "source_std": float(source.std())}
        for shift, target in returns.items():
            of_target = {"target_mean": float(target.mean()), "target_std": float(target.std())}
            drop = float(100 * (1 - target.mean() / source.mean())) if source.mean() else None
            success = float(100 * (target >= cmd.success_frac * source.mean()).mean())
            rows.append(meta | {"shift": shift} | of_source | of_target | {"drop_pct": drop, "success_pct": success})
    fig, ax = pyplot().subplots(figsize=(max(6, 1.2 * len(shifts) * len(loaded)), 4))
    width = 0.8 / len(loaded)  # grouped bars: each model's mean target return (std as error bar) labelled with its success
    for j, (meta, *_) in enumerate(loaded):
        mine = [r for r in rows if r["model"] == meta["model"]]
        x = np.arange(len(shifts)) + (j - (len(loaded) - 1) / 2) * width
        bars = ax.bar(x, [r["target_mean"] for r in mine], width, yerr=[r["target_std"] for r in mine], label=meta["model"])
        ax.bar_label(bars, [f"{r['success_pct']:.0f}%" for r in mine], fontsize=6)
    ax.set_xticks(np.arange(len(shifts)), list(shifts), fontsize=7)
    ax.set(ylabel="episode return", title=f"zero-shot transfer, {', '.join(sorted({r['task'] for r in rows}))}: success rates")
    ax.legend(fontsize=7)
    rule = f"success: episode return >= {cmd.success_frac:g} x the source mean return; {cmd.episodes} episodes per condition"
    save_figure(fig, out / "transfer.png", rule)
    write_csv(out / "transfer.csv", rows)
    print_table(rows, ["model", "shift", "source_mean", "target_mean", "target_std", "drop_pct", "success_pct"])
    print(f"{rule} -> {out / 'transfer.png'}, {out / 'transfer.csv'}")


@dataclass
class Speed:
    """Paper Table II: plan latency (one act()), plans/s and update time per model size, family and K, one variant after
    another; rel_speed = the mlp's plan time / this one's, vs_mlp = plan + update over the mlp's (more in bench/speed.py)."""

    out: Path = Path("results/speed.csv")
    """output CSV"""
    sizes: list[int] = field(default_factory=lambda: [1, 5])
    """model sizes"""
    dynamics: list[prism.Family] = field(default_factory=lambda: ["mlp", "prism"])
    """families (prism and moe once per --num-experts); a size's mlp is the baseline of rel_speed"""
    num_experts: list[int] = field(default_factory=lambda: [2, 4, 6])
    """K of the prism/moe variants"""
    num_samples: int = 512
    """MPPI samples per plan"""
    iterations: int = 6
    """MPPI iterations per plan"""
    task: str = "walker-run"
    """task whose observation and action sizes are used"""
    repeats: int = 50
    """timed calls of each kind (after 5 warm-up calls)"""
    threads: int = 0
    """torch threads (0: default)"""
    device: str = "auto"
    """torch device"""
    compile: bool = False
    """torch.compile the planner and the losses (TDMPC2.compile), as train.py --compile"""
    precision: tdmpc.Precision = "fp32"
    """bf16: matmuls in bfloat16 (torch.autocast), as train.py --precision"""


def median_seconds(fn, repeats: int, device: str, warmup: int = 0) -> float:
    """Median wall time of fn() over `repeats` calls after `warmup` untimed ones (CUDA synchronised around each)."""
    sync, times = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None), []
    for i in range(warmup + repeats):
        sync()
        start = time.perf_counter()
        fn()
        sync()
        times += [time.perf_counter() - start] if i >= warmup else []
    return float(np.median(times))


def speed_agent(cmd: Speed, size: int, family: str, num_experts: int, env, **settings) -> tdmpc.TDMPC2:
    """The model-size preset planning --num-samples x --iterations, compiled with --compile; settings: more AgentConfig."""
    n = cmd.num_samples  # TD-MPC2's 24 policy trajectories and 64 elites, at most a quarter of the samples each
    planner = dict(num_samples=n, iterations=cmd.iterations, num_pi_trajs=min(24, n // 4), num_elites=min(64, n // 4))
    cfg = tdmpc.AgentConfig(dynamics=family, num_experts=num_experts, model_size=size, **planner, **settings)
    agent = tdmpc.TDMPC2(cfg, env.obs_dim, env.action_dim, device=resolve_device(cmd.device), precision=cmd.precision)
    if cmd.compile:
        agent.compile()
    return agent


def random_batch(agent: tdmpc.TDMPC2, obs_dim: int) -> tuple[torch.Tensor, ...]:
    """update()'s obs (H+1, B, O), action (H, B, A), reward (H, B, 1), of random values (an update's cost ignores them)."""
    (H, B), A, dev = (agent.cfg.horizon, agent.cfg.batch_size), agent.action_dim, agent.device
    return torch.randn(H + 1, B, obs_dim, device=dev), torch.rand(H, B, A, device=dev) * 2 - 1, torch.randn(H, B, 1).to(dev)


def agent_timings(cmd: Speed, agent: tdmpc.TDMPC2, env) -> dict:
    """Parameter counts, median times of one act() and one update() (of a random_batch) after 5 warm-ups (and compiles)."""
    m, count, device = agent.model, prism.count_parameters, str(agent.device)
    obs = env.reset()
    batch = random_batch(agent, env.obs_dim)
    plan_s = median_seconds(lambda: agent.act(obs, t0=False), cmd.repeats, device, warmup=5)
    update_s = median_seconds(lambda: agent.update(*batch), cmd.repeats, device, warmup=5)
    params = {"params": count(m) - count(m.target_qs), "dyn_reward_params": count(m.dynamics) + count(m.reward)}
    times = {"plan_s": plan_s, "plan_ms": plan_s * 1e3, "plans_per_s": 1 / plan_s, "update_s": update_s, "device": device}
    settings = {"threads": torch.get_num_threads(), "compile": cmd.compile, "precision": cmd.precision}
    return {"mlp_dim": agent.cfg.widths()["mlp"]} | params | times | settings


def speed_variants(cmd: Speed) -> list[tuple]:
    """(size, name, family, K) of every row: the mlp once per size, prism and moe once per K."""
    ks = {family: [4] if family == "mlp" else cmd.num_experts for family in cmd.dynamics}  # the mlp's 4 is unused
    rows = [(size, family, k) for size in cmd.sizes for family in cmd.dynamics for k in ks[family]]
    return [(size, family if family == "mlp" else f"{family} K={k}", family, k) for size, family, k in rows]


def with_rel_speed(rows: list[dict]) -> list[dict]:
    """rel_speed (the size's mlp plan time / this one's) and vs_mlp (plan + update over the mlp's) of every row."""
    mlp = {r["model_size"]: r for r in rows if r["model"] == "mlp"}
    for r in rows:
        base = mlp.get(r["model_size"])
        r["rel_speed"] = base["plan_s"] / r["plan_s"] if base else None
        r["vs_mlp"] = (r["plan_s"] + r["update_s"]) / (base["plan_s"] + base["update_s"]) if base else None
    return rows


def run_speed(cmd: Speed) -> None:
    require_positive(cmd, "repeats", "num_samples", "iterations", num_experts=min(cmd.num_experts, default=1))
    if warning := tdmpc.precision_warning(resolve_device(cmd.device), cmd.precision):
        print(warning, file=sys.stderr)
    torch.set_num_threads(cmd.threads or torch.get_num_threads())
    env, rows = envs.make_env(cmd.task, 0), []
    for size, name, family, k in speed_variants(cmd):
        torch.compiler.reset()  # every variant compiles afresh: torch.compile keeps only a few graphs per function
        torch.manual_seed(0)
        rows.append({"model_size": size, "model": name} | agent_timings(cmd, speed_agent(cmd, size, family, k, env), env))
    with_rel_speed(rows)
    write_csv(cmd.out, rows)
    print_table(rows, ["model_size", "model", "dyn_reward_params", "plan_ms", "plans_per_s", "update_s", "rel_speed", "vs_mlp"])
    print(f"rel_speed: the mlp's plan time / this one; vs_mlp: plan + update / the mlp's -> {cmd.out}")


COMMANDS = {
    "returns": (Returns, run_returns),
    "curves": (Curves, run_curves),
    "fidelity": (Fidelity, run_fidelity),
    "gating": (Gating, run_gating),
    "tsne": (Tsne, run_tsne),
    "transfer": (Transfer, run_transfer),
    "speed": (Speed, run_speed),
    "gradients": (Gradients, run_gradients),
}


def cli(argv: list[str]) -> int:
    """The command line: run one subcommand; errors a user can fix become one line and exit code 2."""
    commands = {name: cls for name, (cls, _) in COMMANDS.items()}
    cmd = parse_cli(lambda: tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog="eval.py"))
    try:
        {cls: run for cls, run in COMMANDS.values()}[type(cmd)](cmd)
        return 0
    except (UsageError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli(sys.argv[1:]))
