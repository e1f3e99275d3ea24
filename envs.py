"""The environments of PRISM-WM: DeepMind Control Suite tasks (stock and the 11 custom MT30 ones), Gymnasium and MyoSuite.

Implements:
- `make_env(task, seed)`: a task by name with action repeat, flat float32 observations and `done` at the time limit: a DMC
  task by TD-MPC2's name ("walker-run"; TASKS, sets in TASK_SETS), truncated at 1000 env steps, never terminated, or a Gymnasium
  id ("Hopper-v5") or MyoSuite name ("myo-reach") through GymEnv. `make_envs`: one per task, multi-task padded (PaddedEnv).
- The 11 custom MT30 tasks (walker/cheetah/hopper backwards, cheetah run-front/run-back/jump, a three-link reacher
  generated from the stock model with dm_control's mjcf, cup-spin, pendulum-spin), written here as dm_control Task
  subclasses with their own rewards in [0, 1] per control step.
- Boolean foot/ground (or effector/object) contact vectors per domain or Gymnasium env, for the gate-contact mutual information.
- An external push on the root body through `xfrc_applied`, and physics shifts (friction, mass, solref/solimp)
  for the zero-shot transfer test.

Run: python -c "import envs; e = envs.make_env('walker-run', 0); print(e.reset().shape)"
"""

import os

# The OpenGL backend is loaded when something first renders (load_renderer), not at import: a machine without EGL (a GPU
# server, a container) still trains and tests. MUJOCO_GL names it (default egl: Mesa's software EGL works without a GPU).
MUJOCO_GL = os.environ.get("MUJOCO_GL", "egl")
os.environ["MUJOCO_GL"] = "disable"  # dm_control reads it once, at import

import difflib
import re

import mujoco
import numpy as np
from dm_control import _render, mjcf, suite
from dm_control.rl import control
from dm_control.suite import ball_in_cup, cheetah, hopper, pendulum, reacher, walker
from dm_control.utils import rewards

os.environ["MUJOCO_GL"] = MUJOCO_GL  # the user's setting again, for child processes

EPISODE_ENV_STEPS = 1000  # every DMC task here: time limit / control timestep
_INF = float("inf")

# ----------------------------------------------------------------------------- Task names, task sets, contact tables


def _task_name(domain: str, task: str) -> str:
    """dm_control (domain, task) -> TD-MPC2 name: ball_in_cup -> cup, point_mass -> pointmass, other '_' -> '-'."""
    domain = {"ball_in_cup": "cup", "point_mass": "pointmass"}.get(domain, domain)
    return f"{domain}-{task}".replace("_", "-")


# TD-MPC2's DMC set also uses dog and quadruped, which dm_control files under EXTRA rather than BENCHMARKING.
_STOCK_EXTRA = (
    ("dog", "stand"),
    ("dog", "walk"),
    ("dog", "trot"),
    ("dog", "run"),
    ("quadruped", "walk"),
    ("quadruped", "run"),
)
_STOCK: dict[str, tuple[str, str]] = {_task_name(d, t): (d, t) for d, t in suite.BENCHMARKING + _STOCK_EXTRA}

# custom task -> (dm_control domain, stock parent task); _load_custom builds them.
_CUSTOM: dict[str, tuple[str, str]] = {
    "walker-walk-backwards": ("walker", "walk"),
    "walker-run-backwards": ("walker", "run"),
    "cheetah-run-backwards": ("cheetah", "run"),
    "cheetah-run-front": ("cheetah", "run"),
    "cheetah-run-back": ("cheetah", "run"),
    "cheetah-jump": ("cheetah", "run"),
    "hopper-hop-backwards": ("hopper", "hop"),
    "reacher-three-easy": ("reacher", "easy"),
    "reacher-three-hard": ("reacher", "hard"),
    "cup-spin": ("ball_in_cup", "catch"),
    "pendulum-spin": ("pendulum", "swingup"),
}

TASKS: list[str] = list(_STOCK) + list(_CUSTOM)
MT30: list[str] = [
    *("walker-stand", "walker-walk", "walker-run", "cheetah-run", "reacher-easy", "reacher-hard", "acrobot-swingup"),
    *("pendulum-swingup", "cartpole-balance", "cartpole-balance-sparse", "cartpole-swingup", "cartpole-swingup-sparse"),
    *("cup-catch", "finger-spin", "finger-turn-easy", "finger-turn-hard", "fish-swim", "hopper-stand", "hopper-hop"),
    *_CUSTOM,
]
TASK_SETS: dict[str, list[str]] = {
    "mt30": MT30,
    "walker": ["walker-stand", "walker-walk", "walker-run"],
    "cheetah": ["cheetah-run", "cheetah-run-backwards", "cheetah-jump"],
    "cartpole": ["cartpole-balance", "cartpole-swingup"],
}

# domain -> {entry name: (geoms on one side, geoms on the other)}; an entry is True while any pair of them touches.
_CONTACTS: dict[str, dict[str, tuple[tuple[str, ...], tuple[str, ...]]]] = {
    "walker": {"left_foot": (("left_foot",), ("floor",)), "right_foot": (("right_foot",), ("floor",))},
    "cheetah": {name: ((name,), ("ground",)) for name in ("bfoot", "ffoot", "bshin", "fshin")},
    "hopper": {"foot": (("foot",), ("floor",))},
    "humanoid": {
        "left_foot": (("left_left_foot", "right_left_foot"), ("floor",)),
        "right_foot": (("left_right_foot", "right_right_foot"), ("floor",)),
    },
    "quadruped": {
        leg: ((f"foot_{leg}", f"toe_{leg}"), ("floor",)) for leg in ("front_left", "front_right", "back_left", "back_right")
    },
    "dog": {
        "hind_left": (("foot_L_collision", "toe_L0_collision", "toe_L1_collision", "toe_L2_collision"), ("floor",)),
        "hind_right": (("foot_R_collision", "toe_R0_collision", "toe_R1_collision", "toe_R2_collision"), ("floor",)),
        "front_left": (("hand_L_collision", "finger_L0_collision", "finger_L1_collision", "finger_L2_collision"), ("floor",)),
        "front_right": (("hand_R_collision", "finger_R0_collision", "finger_R1_collision", "finger_R2_collision"), ("floor",)),
    },
    "finger": {"fingertip_spinner": (("fingertip", "distal"), ("cap1", "cap2"))},
    "ball_in_cup": {"ball_cup": (("ball",), tuple(f"cup_part_{i}" for i in range(5)))},
    "manipulator": {
        "fingers_ball": (("finger1", "finger2", "fingertip1", "fingertip2"), ("ball",)),
        "thumb_ball": (("thumb1", "thumb2", "thumbtip1", "thumbtip2"), ("ball",)),
    },
}


def check_task(task: str) -> None:
    """Raise a one-line ValueError, naming the closest of TASKS, for a task not in TASKS nor a Gymnasium id that makes."""
    if task in _STOCK or task in _CUSTOM:
        return
    if is_gym(task):
        _gym_make(task).close()
        return
    close = difflib.get_close_matches(task, TASKS, n=3)
    hint = f"; did you mean: {', '.join(close)}?" if close else ""
    raise ValueError(f'unknown task "{task}"{hint} (see envs.TASKS)')


def expand_tasks(tasks: list[str]) -> list[str]:
    """--tasks with named sets (TASK_SETS) replaced by their tasks; a ValueError for unknown or repeated tasks or fewer than 2."""
    expanded = [t for name in tasks for t in TASK_SETS.get(name, [name])]
    for task in expanded:
        try:
            check_task(task)
        except ValueError as e:
            raise ValueError(f"--tasks: {e}; named sets: {', '.join(TASK_SETS)}") from None
    repeated = sorted({t for t in expanded if expanded.count(t) > 1})
    if repeated:
        raise ValueError(f"--tasks lists {', '.join(repeated)} more than once (named sets count too): give each task once")
    if len(expanded) < 2:
        raise ValueError(f"--tasks needs at least 2 tasks (got {', '.join(expanded)}): use --task for single-task training")
    return expanded


def set_name(tasks: list[str]) -> str:
    """A multi-task run's name: its named set (TASK_SETS), else mt{number of tasks}."""
    return next((k for k, v in TASK_SETS.items() if v == tasks), f"mt{len(tasks)}")


def pad(x: np.ndarray, dim: int) -> np.ndarray:
    """Zero-pad the last axis of x to dim (multi-task observations/actions share one size, as in TD-MPC2)."""
    assert x.shape[-1] <= dim, f"cannot pad size {x.shape[-1]} to {dim}"
    return np.concatenate([x, np.zeros((*x.shape[:-1], dim - x.shape[-1]), x.dtype)], axis=-1)


# ------------------------------------------------------------ Custom tasks: stock physics, our rewards


def _backwards(speed: float, target: float, margin: float, value_at_margin: float) -> float:
    """tolerance of a horizontal speed that is rewarded at <= -target (moving backwards), 0 when moving forwards."""
    return rewards.tolerance(speed, bounds=(-_INF, -target), margin=margin, value_at_margin=value_at_margin, sigmoid="linear")


class WalkerBackwards(walker.PlanarWalker):
    """Walker moving backwards: stock stand reward x (5 move + 1) / 6, move = linear tolerance of velocity <= -speed."""

    def get_reward(self, physics):
        standing = rewards.tolerance(physics.torso_height(), bounds=(walker._STAND_HEIGHT, _INF), margin=walker._STAND_HEIGHT / 2)
        upright = (1 + physics.torso_upright()) / 2
        stand_reward = (3 * standing + upright) / 4
        move = _backwards(physics.horizontal_velocity(), self._move_speed, self._move_speed / 2, value_at_margin=0.5)
        return stand_reward * (5 * move + 1) / 6


class CheetahRunBackwards(cheetah.Cheetah):
    """Cheetah running backwards: linear tolerance of speed <= -10 m/s (0 at standstill), mirror of cheetah-run."""

    def get_reward(self, physics):
        return _backwards(physics.speed(), cheetah._RUN_SPEED, cheetah._RUN_SPEED, value_at_margin=0)


class CheetahRunOneFoot(cheetah.Cheetah):
    """Cheetah running on one foot: linear tolerance of speed >= 5 m/s x gaussian of the lifted foot >= 0.25 m over the other."""

    def __init__(self, lifted: str, support: str, random=None):
        self._lifted, self._support = lifted, support  # run-front lifts "bfoot" over "ffoot"; run-back the reverse
        super().__init__(random=random)

    def get_reward(self, physics):
        run = rewards.tolerance(physics.speed(), bounds=(5, _INF), margin=5, value_at_margin=0, sigmoid="linear")
        # Relative height, so a jump with both feet up does not count; at rest the feet are within 0.05 m of each other,
        # where the gaussian margin leaves about 0.1 credit.
        lift = physics.named.data.xpos[self._lifted, "z"] - physics.named.data.xpos[self._support, "z"]
        return run * rewards.tolerance(lift, bounds=(0.25, _INF), margin=0.2)


class CheetahJump(cheetah.Cheetah):
    """Cheetah jumping: linear tolerance of torso height >= 1 m (0 at its 0.6 m rest) x torso level (zz >= cos 30 deg)."""

    def get_reward(self, physics):
        height = rewards.tolerance(
            physics.named.data.xpos["torso", "z"], bounds=(1.0, _INF), margin=0.4, value_at_margin=0, sigmoid="linear"
        )
        # Level torso, so rearing up on the back legs (torso vertical) does not count as a jump.
        cos30 = np.cos(np.deg2rad(30))
        level = rewards.tolerance(
            physics.named.data.xmat["torso", "zz"], bounds=(cos30, 1), margin=cos30, value_at_margin=0, sigmoid="linear"
        )
        return height * level


class HopperHopBackwards(hopper.Hopper):
    """Hopper hopping backwards: stock standing term x linear tolerance of speed <= -2 m/s."""

    def get_reward(self, physics):
        standing = rewards.tolerance(physics.height(), (hopper._STAND_HEIGHT, 2))
        return standing * _backwards(physics.speed(), hopper._HOP_SPEED, hopper._HOP_SPEED / 2, value_at_margin=0.5)


class ReacherThree(reacher.Reacher):
    """Three-link reacher: stock reacher reward, tolerance of finger-target distance within target + finger radii."""


class CupSpin(ball_in_cup.BallInCup):
    """Ball swung round the cup: linear tolerance of |angular speed about anchor| >= 8 rad/s x gaussian of distance >= 0.2 m."""

    def get_reward(self, physics):
        r = physics.named.data.xpos["ball", ["x", "z"]] - physics.named.data.site_xpos["cup", ["x", "z"]]  # (2,)
        # (2,) relative velocity; the slide joints are world-aligned, so qvel is the bodies' x/z velocity.
        v = physics.named.data.qvel[["ball_x", "ball_z"]] - physics.named.data.qvel[["cup_x", "cup_z"]]
        distance = np.linalg.norm(r)
        omega = (r[0] * v[1] - r[1] * v[0]) / (distance**2 + 1e-6)  # planar angular velocity of the ball about the anchor
        # 8 rad/s: a free pendulum swing of the ball averages well below it; a taut loop on the 0.3 m string needs 6-13 rad/s.
        spin = rewards.tolerance(abs(omega), bounds=(8, _INF), margin=8, value_at_margin=0, sigmoid="linear")
        return spin * rewards.tolerance(distance, bounds=(0.2, _INF), margin=0.1)  # ball in or near the cup does not count


class PendulumSpin(pendulum.SwingUp):
    """Pendulum spinning: linear tolerance of |angular velocity| >= 5 rad/s, 0 when still (upright or not)."""

    def get_reward(self, physics):
        return rewards.tolerance(
            abs(physics.angular_velocity()[0]), bounds=(5, _INF), margin=5, value_at_margin=0, sigmoid="linear"
        )


def _three_link_reacher() -> reacher.Physics:
    """The stock two-link reacher rebuilt with three 0.08 m links (same 0.24 m reach), a third hinge and motor."""
    xml, assets = reacher.get_model_and_assets()
    model = mjcf.from_xml_string(xml, assets=assets)
    model.model = "three-link planar reacher"
    link = 0.08
    model.find("geom", "arm").fromto = [0, 0, 0, link, 0, 0]
    hand = model.find("body", "hand")
    hand.pos = [link, 0, 0]
    model.find("geom", "hand").fromto = [0, 0, 0, link, 0, 0]
    model.find("body", "finger").remove()
    digit = hand.add("body", name="digit", pos=[link, 0, 0])
    digit.add("geom", name="digit", type="capsule", fromto=[0, 0, 0, link * 5 / 6, 0, 0], size=[0.01], material="self")
    digit.add("joint", name="knuckle", limited=True, range=[-160, 160])  # degrees, like the stock wrist
    finger = digit.add("body", name="finger", pos=[link, 0, 0])  # the fingertip moves to the new end of the chain
    finger.add("camera", name="hand", pos=[0, 0, 0.2], mode="track")
    finger.add("geom", name="finger", type="sphere", size=[0.01], material="effector")
    model.actuator.add("motor", name="knuckle", joint="knuckle")
    return reacher.Physics.from_xml_string(model.to_xml_string(), model.get_assets())


def _custom_environment(domain, physics, task, control_timestep: float | None = None) -> control.Environment:
    """A custom task wrapped like the stock suite's: the domain module's time limit; control_timestep None = one physics step."""
    return control.Environment(physics, task, time_limit=domain._DEFAULT_TIME_LIMIT, control_timestep=control_timestep)


def _load_custom(task: str, seed: int) -> control.Environment:
    """One of the custom tasks (_CUSTOM) on its domain's stock physics (the three-link reacher's own), seeded like suite.load."""

    def stock_physics(domain):
        return domain.Physics.from_xml_string(*domain.get_model_and_assets())

    if task.startswith("walker-"):
        speed = walker._WALK_SPEED if task == "walker-walk-backwards" else walker._RUN_SPEED
        return _custom_environment(walker, stock_physics(walker), WalkerBackwards(speed, random=seed), walker._CONTROL_TIMESTEP)
    if task.startswith("cheetah-"):
        make_task = {
            "cheetah-run-backwards": CheetahRunBackwards,
            "cheetah-run-front": lambda random: CheetahRunOneFoot("bfoot", "ffoot", random=random),
            "cheetah-run-back": lambda random: CheetahRunOneFoot("ffoot", "bfoot", random=random),
            "cheetah-jump": CheetahJump,
        }
        return _custom_environment(cheetah, stock_physics(cheetah), make_task[task](random=seed))
    if task == "hopper-hop-backwards":
        hop_backwards = HopperHopBackwards(hopping=True, random=seed)
        return _custom_environment(hopper, stock_physics(hopper), hop_backwards, hopper._CONTROL_TIMESTEP)
    if task.startswith("reacher-three-"):
        size = reacher._BIG_TARGET if task == "reacher-three-easy" else reacher._SMALL_TARGET
        return _custom_environment(reacher, _three_link_reacher(), ReacherThree(size, random=seed))
    if task == "cup-spin":
        return _custom_environment(ball_in_cup, stock_physics(ball_in_cup), CupSpin(random=seed), ball_in_cup._CONTROL_TIMESTEP)
    assert task == "pendulum-spin", task
    return _custom_environment(pendulum, stock_physics(pendulum), PendulumSpin(random=seed))


# ----------------------------------------------------------------------------- DMC tasks: physics shifts, the wrapper, contacts


def _shift_physics(physics, friction_scale: float, mass_scale: float, solref, solimp) -> None:
    """Zero-shot transfer shifts, applied to the model once after loading (they survive resets)."""
    model = physics.model
    model.geom_friction[:] *= friction_scale
    if mass_scale != 1.0:
        model.body_mass[:] *= mass_scale
        model.body_inertia[:] *= mass_scale
        mujoco.mj_setConst(model.ptr, physics.data.ptr)  # recompute subtree masses (used by the COM velocity sensors)
    if solref is not None:
        if len(solref) != 2:
            raise ValueError(f"solref needs 2 values (timeconst, dampratio), got {tuple(solref)}")
        model.geom_solref[:] = solref
    if solimp is not None:
        if len(solimp) not in (3, 5):
            raise ValueError(f"solimp needs 3 or 5 values (dmin, dmax, width[, midpoint, power]), got {tuple(solimp)}")
        model.geom_solimp[:, : len(solimp)] = solimp


class DMCEnv:
    """One DMC task: action repeat, flat float32 observations, done at the time limit, contacts and pushes."""

    def __init__(self, task: str, env: control.Environment, domain: str, action_repeat: int, episode_length: int | None = None):
        self.task = task
        self.action_repeat = action_repeat
        self.episode_length = episode_length or EPISODE_ENV_STEPS // action_repeat
        self._env = env
        spec = env.action_spec()
        self._action_low, self._action_high = spec.minimum.astype(np.float32), spec.maximum.astype(np.float32)
        self.action_dim = int(spec.shape[0])
        self.obs_dim = int(sum(np.prod(s.shape, dtype=int) for s in env.observation_spec().values()))
        model = env.physics.model
        pairs = _CONTACTS.get(domain, {})
        self.contact_names, self._contact_geoms = list(pairs), _geom_pairs(model.ptr, pairs)
        names = [model.id2name(i, "body") for i in range(model.nbody)]
        self._root_body = "torso" if "torso" in names else names[1]  # the domain's root body (first child of world)
        self.seconds_per_step = env.control_timestep() * action_repeat
        self.can_terminate = False  # DMC: time limits only
        self._t = 0

    @property
    def physics(self):
        return self._env.physics

    @staticmethod
    def _flat_observation(time_step) -> np.ndarray:
        return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in time_step.observation.values()])

    def reset(self) -> np.ndarray:
        """Start an episode (clears any push: MuJoCo's reset zeroes xfrc_applied). Returns (obs_dim,) float32."""
        self._t = 0
        return self._flat_observation(self._env.reset())

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, dict]:
        """Repeat a clipped action in [-1, 1] action_repeat times; reward is the sum, done at the time limit."""
        action = np.asarray(action, dtype=np.float32)
        assert action.shape == (self.action_dim,), f"{self.task}: action shape {action.shape}, expected ({self.action_dim},)"
        assert self._t < self.episode_length, f"{self.task}: episode is over, call reset()"
        action = np.clip(action, -1.0, 1.0)
        action = self._action_low + (action + 1) / 2 * (self._action_high - self._action_low)  # identity on DMC's [-1, 1]
        reward = 0.0
        for _ in range(self.action_repeat):
            time_step = self._env.step(action)
            reward += time_step.reward or 0.0
            if time_step.last():
                break
        self._t += 1
        done = self._t >= self.episode_length or time_step.last()
        if done:
            self._t = self.episode_length
        return self._flat_observation(time_step), float(reward), bool(done), {"terminated": False}  # DMC: time limits only

    def get_rng_state(self) -> dict:
        """The task's random state (it draws each episode's initial state): plain data, for checkpoints."""
        _, keys, pos, has_gauss, cached = self._env.task.random.get_state()
        return {"keys": keys.tolist(), "pos": int(pos), "has_gauss": int(has_gauss), "cached": float(cached)}

    def set_rng_state(self, state: dict) -> None:
        """Restore a get_rng_state()."""
        keys = np.array(state["keys"], dtype=np.uint32)
        self._env.task.random.set_state(("MT19937", keys, state["pos"], state["has_gauss"], state["cached"]))

    def contacts(self) -> np.ndarray:
        """(len(contact_names),) bool: which of the domain's geom-group pairs touch now."""
        return _touching(self.physics.data, self._contact_geoms)

    def push(self, force: np.ndarray, body: str | None = None) -> None:
        """Apply a world-frame force (N) to a body (default: the root body) until push(zeros) or reset()."""
        force = np.asarray(force, dtype=np.float64)
        assert force.shape == (3,), f"force shape {force.shape}, expected (3,)"
        self.physics.named.data.xfrc_applied[body or self._root_body, :3] = force

    def render(self, width: int = 320, height: int = 240, camera_id: int = 0) -> np.ndarray:
        """(height, width, 3) uint8 frame."""
        load_renderer()
        return self.physics.render(height=height, width=width, camera_id=camera_id)


def _geom_pairs(model: mujoco.MjModel, table: dict) -> list[tuple[list[int], list[int]]]:
    """A contact table's entries {name: (geom names, geom names)}, in order, as geom ids of a MuJoCo model."""

    def geom_ids(names):
        return [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) for name in names]

    return [(geom_ids(a), geom_ids(b)) for a, b in table.values()]


def _touching(data: mujoco.MjData, geom_pairs: list) -> np.ndarray:
    """(len(geom_pairs),) bool: whether any geom of each pair's first group touches one of its second now."""
    first, second = data.contact.geom[: data.ncon].T  # (ncon,) each: the two geom ids of each active contact
    touching = [(np.isin(first, a) & np.isin(second, b) | np.isin(first, b) & np.isin(second, a)).any() for a, b in geom_pairs]
    return np.array(touching, dtype=bool)


def load_renderer() -> None:
    """Load the OpenGL backend that MUJOCO_GL names into dm_control, once (dm_control's own importers)."""
    importers = {"egl": _render._import_egl, "glfw": _render._import_glfw, "osmesa": _render._import_osmesa}
    if _render.BACKEND in _render.constants.NO_RENDERER and MUJOCO_GL in importers:
        _render.Renderer = importers[MUJOCO_GL]()  # imports the backend's OpenGL bindings
        _render.BACKEND = MUJOCO_GL


def make_env(
    task: str,
    seed: int,
    action_repeat: int | None = None,
    friction_scale: float = 1.0,
    mass_scale: float = 1.0,
    solref: tuple[float, float] | None = None,
    solimp: tuple[float, ...] | None = None,
    episode_length: int | None = None,
) -> "DMCEnv | GymEnv":
    """Build a task by name (TASKS, a Gymnasium id or a MyoSuite name), seeded (DMC: the task's random state; Gymnasium: the
    first reset), a DMC one optionally with shifted physics. action_repeat defaults to TD-MPC2's (default_action_repeat);
    episode_length (agent steps) cuts episodes short of the time limit, for smoke tests."""
    check_task(task)
    if is_gym(task):
        if friction_scale != 1.0 or mass_scale != 1.0 or solref is not None or solimp is not None:
            raise ValueError(f"physics shifts are for DMC tasks; {task} is a Gymnasium one")
        return GymEnv(task, seed, action_repeat or 1, episode_length)
    action_repeat = action_repeat or 2
    if action_repeat < 1:
        raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
    if episode_length is not None and not 1 <= episode_length <= EPISODE_ENV_STEPS // action_repeat:
        raise ValueError(f"episode_length must be between 1 and {EPISODE_ENV_STEPS // action_repeat}, got {episode_length}")
    if friction_scale <= 0 or mass_scale <= 0:
        raise ValueError(f"friction_scale and mass_scale must be > 0, got {friction_scale}, {mass_scale}")
    if task in _CUSTOM:
        domain = _CUSTOM[task][0]
        env = _load_custom(task, seed)
    else:
        domain, name = _STOCK[task]
        env = suite.load(domain, name, task_kwargs={"random": seed})
    _shift_physics(env.physics, friction_scale, mass_scale, solref, solimp)
    return DMCEnv(task, env, domain, action_repeat, episode_length)


# ------------------------------------------------------------ Gymnasium and MyoSuite tasks

# TD-MPC2's MyoSuite names -> MyoSuite's ids: 100-step episodes, no action repeat, success = info["solved"] at the end.
# Each hand task comes fixed ("myo-reach": myoHandReachFixed-v0) and randomized ("myo-reach-hard": myoHandReachRandom-v0).
_MYO_TASKS = (("reach", "Reach"), ("pose", "Pose"), ("obj-hold", "ObjHold"), ("key-turn", "KeyTurn"), ("pen-twirl", "PenTwirl"))
MYOSUITE: dict[str, str] = {
    f"myo-{name}{hard}": f"myoHand{myo_name}{'Random' if hard else 'Fixed'}-v0"
    for name, myo_name in _MYO_TASKS
    for hard in ("", "-hard")
}
MYOSUITE_EPISODE, MYOSUITE_INSTALL = 100, "pip install -r requirements-myosuite.txt"

# Gymnasium MuJoCo env class -> {entry name: (foot geoms, floor geoms)}
_ANT_ANKLES = {"front_left": "left_ankle_geom", "front_right": "right_ankle_geom",
               "back_left": "third_ankle_geom", "back_right": "fourth_ankle_geom"}  # fmt: skip
_GYM_CONTACTS: dict[str, dict[str, tuple[tuple[str, ...], tuple[str, ...]]]] = {
    "HopperEnv": {"foot": (("foot_geom",), ("floor",))},
    "Walker2dEnv": {"right_foot": (("foot_geom",), ("floor",)), "left_foot": (("foot_left_geom",), ("floor",))},
    "AntEnv": {leg: ((geom,), ("floor",)) for leg, geom in _ANT_ANKLES.items()},
    "HumanoidEnv": {"right_foot": (("right_foot",), ("floor",)), "left_foot": (("left_foot",), ("floor",))},
    "HalfCheetahEnv": {"bfoot": (("bfoot",), ("floor",)), "ffoot": (("ffoot",), ("floor",))},
}


def is_gym(task: str) -> bool:
    """A Gymnasium id ('Hopper-v5', 'my_module:MyEnv-v0': versioned, which no DMC name is) or a MyoSuite name."""
    return task in MYOSUITE or re.fullmatch(r"[\w.:/-]+-v\d+", task) is not None


def _gym_make(task: str, **kwargs):
    """gymnasium.make of a Gymnasium id or a MyoSuite name, with one-line errors for a missing package or id."""
    try:
        import gymnasium as gym
    except ImportError:
        raise ValueError(f"--task {task} needs Gymnasium: pip install -r requirements.txt") from None
    if task in MYOSUITE:
        try:
            import myosuite  # noqa: F401  registers its envs with Gymnasium
        except ImportError:
            raise ValueError(f"--task {task} needs MyoSuite: {MYOSUITE_INSTALL}") from None
        kwargs["max_episode_steps"] = MYOSUITE_EPISODE  # TD-MPC2's 100 on every task, not MyoSuite's (ObjHold 75, PenTwirl 50)
    try:
        return gym.make(MYOSUITE.get(task, task), **kwargs)
    except (gym.error.Error, ModuleNotFoundError) as e:
        close = difflib.get_close_matches(task, list(gym.registry), n=3)
        hint = f"did you mean: {', '.join(close)}? " if close else ""
        how = 'gymnasium.register(id="MyEnv-v0", entry_point=...) in a module and pass --task my_module:MyEnv-v0'
        message = f'"{task}" is not a registered Gymnasium id ({type(e).__name__}); {hint}register your own with {how}'
        raise ValueError(message) from None


def can_terminate(task: str) -> bool:
    """Whether episodes of a task may end before their time limit: Gymnasium's (MuJoCo's unhealthy states), not DMC's or
    MyoSuite's (TD-MPC2 runs those to the time limit)."""
    return is_gym(task) and task not in MYOSUITE


def default_action_repeat(task: str) -> int:
    """TD-MPC2's: 2 on DMC, 1 on Gymnasium and MyoSuite."""
    return 1 if is_gym(task) else 2


def default_episode_length(task: str, action_repeat: int) -> int:
    """Agent steps per episode: DMC's 1000 env steps, a Gymnasium env's time limit, MyoSuite's 100, over action_repeat."""
    if task in MYOSUITE:
        return MYOSUITE_EPISODE // action_repeat
    if not is_gym(task):
        return EPISODE_ENV_STEPS // action_repeat
    env = _gym_make(task)
    limit = env.spec.max_episode_steps if env.spec is not None else None
    env.close()
    if not limit:
        raise ValueError(f"{task} has no time limit in its spec: give --episode-length")
    return limit // action_repeat


def _check_box_spaces(task: str, env) -> None:
    """A one-line ValueError unless a Gymnasium env's observation and action spaces are flat Boxes, the action one bounded."""
    import gymnasium as gym

    for kind, space in (("observation", env.observation_space), ("action", env.action_space)):
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"{task}: its {kind} space is {space}; only flat Box spaces are supported")
    if not (np.isfinite(env.action_space.low).all() and np.isfinite(env.action_space.high).all()):
        raise ValueError(f"{task}: its action space {env.action_space} has infinite bounds; wrap it in one that is bounded")


class GymEnv:
    """A Gymnasium (or MyoSuite) task with Box spaces, the interface of DMCEnv: the agent's [-1, 1] mapped onto the action
    bounds, float32 observations, action repeat, done at a termination, the time limit or episode_length (info["terminated"]
    tells a termination from a truncation), reset(seed=) on the first episode, contacts and pushes on MuJoCo bodies."""

    def __init__(self, task: str, seed: int, action_repeat: int = 1, episode_length: int | None = None):
        env = _gym_make(task)
        if "rgb_array" in env.metadata.get("render_modes", []):  # videos, where the env can draw them
            env.close()
            env = _gym_make(task, render_mode="rgb_array")
        _check_box_spaces(task, env)
        self.task, self.action_repeat = task, action_repeat
        self.episode_length = episode_length or default_episode_length(task, action_repeat)
        self._env = env
        self._seed = seed  # for the first reset, then None
        self._action_low, self._action_high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
        self.obs_dim, self.action_dim = int(env.observation_space.shape[0]), int(env.action_space.shape[0])
        self.myosuite = task in MYOSUITE  # TD-MPC2: no terminations, success = info["solved"]
        self.can_terminate = not self.myosuite
        unwrapped = env.unwrapped
        self.seconds_per_step = getattr(unwrapped, "dt", float("nan")) * action_repeat
        self._model, self._data = getattr(unwrapped, "model", None), getattr(unwrapped, "data", None)  # MuJoCo envs only
        pairs = _GYM_CONTACTS.get(type(unwrapped).__name__, {}) if self._model is not None else {}
        self.contact_names = list(pairs)
        self._contact_geoms = _geom_pairs(self._model, pairs) if pairs else []
        self._t = 0  # agent steps into the episode

    def reset(self) -> np.ndarray:
        """Start an episode; the first one seeds the env's generator, later ones continue it. Returns (obs_dim,) float32."""
        obs, _ = self._env.reset(seed=self._seed)
        self._seed, self._t = None, 0
        return np.asarray(obs, dtype=np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, dict]:
        """Repeat a clipped action in [-1, 1], mapped onto the env's bounds; reward is the sum. info: terminated, success."""
        action = np.asarray(action, dtype=np.float32)
        assert action.shape == (self.action_dim,), f"{self.task}: action shape {action.shape}, expected ({self.action_dim},)"
        assert self._t < self.episode_length, f"{self.task}: episode is over, call reset()"
        action = self._action_low + (np.clip(action, -1.0, 1.0) + 1) / 2 * (self._action_high - self._action_low)
        reward, terminated, truncated = 0.0, False, False
        for _ in range(self.action_repeat):
            obs, r, terminated, truncated, info = self._env.step(action)
            reward += float(r)
            if terminated or truncated:
                break
        terminated = bool(terminated) and self.can_terminate
        self._t += 1
        done = terminated or bool(truncated) or self._t >= self.episode_length
        if done:
            self._t = self.episode_length
        success = float(info.get("solved", info.get("success", 0.0)))
        return np.asarray(obs, dtype=np.float32), reward, done, {"terminated": terminated, "success": success}

    def get_rng_state(self) -> dict:
        """The env's generator (it draws each episode's initial state) and whether the first reset's seed is pending."""
        return {"np_random": self._env.unwrapped.np_random.bit_generator.state, "seed": self._seed}

    def set_rng_state(self, state: dict) -> None:
        """Restore a get_rng_state()."""
        self._env.unwrapped.np_random.bit_generator.state = state["np_random"]
        self._seed = state["seed"]

    def contacts(self) -> np.ndarray:
        """(len(contact_names),) bool: which feet touch the floor now (Hopper, Walker2d, Ant, Humanoid, HalfCheetah)."""
        return _touching(self._data, self._contact_geoms) if self._contact_geoms else np.zeros(0, bool)

    def push(self, force: np.ndarray, body: str | None = None) -> None:
        """Apply a world-frame force (N) to a body (default: the root body, the world's first child) until push(zeros)."""
        if self._data is None:
            raise ValueError(f"{self.task} is not a MuJoCo env: it cannot be pushed")
        body_id = 1 if body is None else mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_BODY, body)
        self._data.xfrc_applied[body_id, :3] = np.asarray(force, dtype=np.float64)

    def render(self, width: int = 320, height: int = 240, camera_id: int = 0) -> np.ndarray:
        """(H, W, 3) uint8 frame from the env's rgb_array renderer, at its own size: the arguments (DMCEnv's) are unused."""
        if self._env.render_mode != "rgb_array":
            raise ValueError(f"{self.task} does not render rgb_array frames: no video")
        return self._env.render()


class PaddedEnv:
    """One task of a multi-task agent: observations zero-padded to the agent's size, actions cut to the task's (TD-MPC2)."""

    def __init__(self, env: DMCEnv | GymEnv, obs_dim: int, action_dim: int):
        self.env, self.obs_dim, self.action_dim = env, obs_dim, action_dim

    def __getattr__(self, name):  # contacts, push, render, episode_length, ... of the task's own env
        return getattr(self.env, name)

    def reset(self):
        return pad(self.env.reset(), self.obs_dim)

    def step(self, action):
        obs, reward, done, info = self.env.step(action[: self.env.action_dim])
        return pad(obs, self.obs_dim), reward, done, info


def make_envs(
    tasks: list[str], seed: int, episode_length: int | None = None, action_repeat: int | None = None, **physics
) -> list:
    """One env per task; with several (DMC), padded to the largest observation and action sizes (PaddedEnv, TD-MPC2's)."""
    made = [make_env(task, seed, action_repeat, episode_length=episode_length, **physics) for task in tasks]
    if len(made) == 1:
        return made
    return [PaddedEnv(e, max(e.obs_dim for e in made), max(e.action_dim for e in made)) for e in made]
