"""One rollout path: every body is stepped through `envs.perturbed.PerturbedEnv`, every seed
comes from `envs.seeds`.

Read from the source (as `test_layers.py` reads imports): outside the environments themselves
and the bare-loop benchmark, an env is stepped only where it is known to be the wrapper; raw
MuJoCo steps only in the envs and the planner's own model copy; no action is multiplied by
gains by hand. Then checked by running: the rollouts below reach the bodies' `step` only
through the wrapper.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

import rwm_lab
from rwm_lab.core.perturb import PerturbationState, apply_perturbation
from rwm_lab.envs import seeds
from rwm_lab.envs.dmc import DMCEnv
from rwm_lab.envs.perturbed import PerturbedEnv, as_perturbed, fixed_state
from rwm_lab.envs.pointmass import PointMassReach

PACKAGE = Path(rwm_lab.__file__).parent
ROOT = PACKAGE.parent
FILES = sorted([*PACKAGE.rglob("*.py"), *(ROOT / "scripts").glob("*.py")])
ENVS = PACKAGE / "envs"
BENCH = PACKAGE / "studies" / "bench.py"
"""The bare-loop benchmark times `env.step` against the session's step: it must call it."""
PLANNER = PACKAGE / "agents" / "mppi.py"
"""The MPPI planner rolls out its own copy of the model (raw MuJoCo, batched)."""
WRAPPERS = ("PerturbedEnv", "as_perturbed")


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def _exempt(path: Path) -> bool:
    return path.is_relative_to(ENVS) or path == BENCH


def _returns_wrapper(tree: ast.Module) -> set[str]:
    """Module functions whose return annotation names the wrapper (e.g. a trainer's make_env)."""
    return {
        n.name
        for n in ast.walk(tree)
        if isinstance(n, ast.FunctionDef)
        and n.returns is not None
        and "PerturbedEnv" in ast.unparse(n.returns)
    }


def _wrapped_names(tree: ast.Module) -> set[str]:
    """Names (`env`, `self.body`) the module binds to the wrapper: assigned from an expression
    that calls it or a function returning it, or parameters annotated with it."""
    makers = set(WRAPPERS) | _returns_wrapper(tree)
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign):
            calls = {
                ast.unparse(c.func).split(".")[-1]
                for c in ast.walk(node.value)
                if isinstance(c, ast.Call)
            }
            if calls & makers:
                names |= {ast.unparse(t) for t in node.targets}
        elif isinstance(node, ast.arg) and "PerturbedEnv" in ast.unparse(
            node.annotation or ast.Constant(None)
        ):
            names.add(node.arg)
    return names


def _unwrapped_steps(tree: ast.Module) -> list[str]:
    """`<env>.step(action)` calls on a receiver that says env or body (optimisers and the loop
    step without an argument) and is not bound to the wrapper: "line receiver"."""
    wrapped = _wrapped_names(tree)
    found = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "step"
            and node.args
        ):
            receiver = ast.unparse(node.func.value)
            said = receiver.lower()
            if ("env" in said or "body" in said) and receiver not in wrapped:
                found.append(f"{node.lineno} {receiver}.step(...)")
    return found


def test_envs_are_stepped_only_through_the_wrapper() -> None:
    """Outside the envs and the benchmark, a body is stepped only where it is the wrapper."""
    offenders = [
        f"{_rel(path)}:{hit}"
        for path in FILES
        if not _exempt(path)
        for hit in _unwrapped_steps(ast.parse(path.read_text()))
    ]
    assert not offenders, "envs stepped outside the rollout wrapper:\n" + "\n".join(offenders)


def test_the_check_catches_a_bare_env_stepped() -> None:
    planted = """
def rollout(scene, policy, wrapped: PerturbedEnv):
    env = build_env(scene, 0)
    body = PerturbedEnv(build_env(scene, 1))
    obs = env.reset()
    obs = env.step(policy(obs) * 2)[0]
    body.step(policy(obs))
    wrapped.step(policy(obs))
"""
    assert _unwrapped_steps(ast.parse(planted)) == ["6 env.step(...)"]


def test_raw_physics_steps_stay_in_the_envs_and_the_planner() -> None:
    """`mujoco.mj_step` and dm_control's `physics.step` only in the envs (`DMCEnv.physics_step`
    is the public way), the planner's model copy and the benchmark; no private sub-steps."""
    offenders = []
    for path in FILES:
        if _exempt(path) or path == PLANNER:
            continue
        source = path.read_text()
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.Call):
                name = ast.unparse(node.func)
                if name.endswith(("mj_step", "physics.step")):
                    offenders.append(f"{_rel(path)}:{node.lineno} {name}(...)")
        if "_n_sub_steps" in source or "_env._env" in source:
            offenders.append(f"{_rel(path)}: reaches into dm_control's private sub-steps")
    assert not offenders, "raw physics outside the envs:\n" + "\n".join(offenders)


def _gain_operand(node: ast.expr) -> bool:
    """`gains`, `g.gains`, `episode_gains`, `gain` (not `gain_low`: a range, not an action's)."""
    name = ast.unparse(node).split(".")[-1].lower()
    return name in ("gain", "gains") or name.endswith("_gains")


def test_no_action_is_perturbed_by_hand() -> None:
    """`a * gains` / `gains * a` and `apply_perturbation` live in core/perturb.py and the wrapper;
    the world model's branches perturb recorded actions (no env step) with the same function."""
    allowed_apply = {PACKAGE / "training" / "world_model_data.py"}
    offenders = []
    for path in FILES:
        if path.is_relative_to(PACKAGE / "core") or path.is_relative_to(ENVS):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            by_hand = isinstance(node, ast.BinOp) and isinstance(node.op, ast.Mult)
            if by_hand and (_gain_operand(node.left) or _gain_operand(node.right)):
                offenders.append(f"{_rel(path)}:{node.lineno} {ast.unparse(node)}")
            if (
                isinstance(node, ast.Call)
                and ast.unparse(node.func).endswith("apply_perturbation")
                and path not in allowed_apply
            ):
                offenders.append(f"{_rel(path)}:{node.lineno} apply_perturbation(...)")
    assert not offenders, "actions perturbed by hand:\n" + "\n".join(offenders)


# ---- the wrapper ----------------------------------------------------------------------------


def test_the_wrapper_executes_the_perturbed_action_bit_for_bit() -> None:
    plain, wrapped = PointMassReach(seed=3), PerturbedEnv(PointMassReach(seed=3))
    rng = np.random.default_rng(0)
    gains = np.array([1.7, 0.4])
    plain.reset(), wrapped.reset()
    wrapped.set_gains(gains)
    for _ in range(50):
        a = rng.uniform(-1, 1, 2)
        expect = plain.step(a * gains)[0]
        got = wrapped.step(a)[0]
        assert np.array_equal(got, expect)
        assert np.array_equal(wrapped.effective_action, a * gains)


def test_no_perturbation_leaves_the_action_as_it_is() -> None:
    wrapped = PerturbedEnv(PointMassReach())
    a = np.array([0.3, -1.1], np.float32)
    wrapped.reset()
    wrapped.step(a)
    assert np.array_equal(wrapped.effective_action, a)
    assert not wrapped.perturbation_now().on


def test_a_held_rotation_swap_and_curl_are_core_perturbs() -> None:
    env = PointMassReach()
    wrapped = PerturbedEnv(env)
    state = PerturbationState(np.array([1.0, 0.5]), 30.0, True, 0, np.array([1, 0]), curl=4.0)
    wrapped.hold(state)
    wrapped.reset()
    a = np.array([0.5, 0.2])
    wrapped.step(a)
    assert np.array_equal(wrapped.effective_action, apply_perturbation(a, state))
    assert env.curl == 4.0  # the field is the body's: set before its step
    wrapped.hold(None)
    wrapped.step(a)
    assert env.curl == 0.0 and np.array_equal(wrapped.effective_action, a)


def test_a_schedule_is_read_at_the_wrappers_own_step_count() -> None:
    from rwm_lab.config.scene import load_scene
    from rwm_lab.core.perturb import Perturbation

    cfg = load_scene("pointmass-gains").perturbation
    pert = Perturbation(cfg, PointMassReach.actuator_names, 5)
    wrapped = PerturbedEnv(PointMassReach(), Perturbation(cfg, PointMassReach.actuator_names, 5))
    wrapped.reset()
    on = []
    for t in range(cfg.offset_steps + 3):
        assert wrapped.steps == t
        state = pert.state(t)
        wrapped.step(np.array([1.0, 1.0]))
        assert np.array_equal(wrapped.effective_action, state.gains)
        on.append(state.on)
    assert not on[0] and on[-1]  # the schedule did switch on within the steps


def test_bad_gains_and_double_wrapping_are_refused() -> None:
    wrapped = PerturbedEnv(PointMassReach())
    with pytest.raises(ValueError, match=r"gains of shape \(3,\); accepted: \(2,\)"):
        wrapped.set_gains([1.0, 1.0, 1.0])
    with pytest.raises(TypeError, match="wrapped already"):
        PerturbedEnv(wrapped)
    assert as_perturbed(wrapped) is wrapped
    assert fixed_state([1.0, 1.0]).on is False


def test_physics_step_is_raw_mujoco_on_the_envs_model() -> None:
    """`DMCEnv.set_state` + `physics_step` equal `n_substeps` `mj_step`s on a fresh MjData."""
    env = DMCEnv("walker", "walk", action_repeat=2)
    env.reset(seed=1)
    q, v = env.data.qpos.copy(), env.data.qvel.copy()
    ctrl = np.linspace(-1, 1, env.action_dim)
    ref = mujoco.MjData(env.model)
    ref.qpos[:], ref.qvel[:], ref.ctrl[:] = q, v, ctrl
    for _ in range(env.n_substeps):
        mujoco.mj_step(env.model, ref)
    env.set_state(q, v)
    assert env.n_substeps == 2 * round(env.control_dt / 2 / env.model.opt.timestep)
    assert np.array_equal(env.physics_step(ctrl), np.concatenate([ref.qpos, ref.qvel]))


# ---- seeds --------------------------------------------------------------------------------


def test_the_seed_formulas_are_the_trainers_own() -> None:
    """The shipped checkpoints and stored data were made with these: they may not change."""
    assert seeds.episode_seed(7, 3) == 7 * 1_000_003 + 3
    assert seeds.episode_seed(7, 3, "world-model") == 7 * 100_003 + 3
    assert seeds.episode_seed(7, 3, "evaluation") == 7 + 20_000 + 3
    assert seeds.evaluation_env_seed(7) == 10_007
    draws = {
        ("collection", None): [7, 17],
        ("collection-episode", 4): [7, 17, 4],
        ("branches", None): [7, 47],
        ("episode-gains", 4): [7, 4, 3],
        ("fit", None): [7, 31],
    }
    for (name, index), words in draws.items():
        got = seeds.stream(7, name, index).random(3)
        assert np.array_equal(got, np.random.default_rng(words).random(3)), name


def test_unknown_seed_uses_are_named() -> None:
    with pytest.raises(ValueError, match="'play': unknown; accepted: training, world-model"):
        seeds.episode_seed(0, 0, "play")
    with pytest.raises(ValueError, match="'noise': unknown; accepted: collection"):
        seeds.stream(0, "noise")


# ---- by running ---------------------------------------------------------------------------


@pytest.fixture
def callers(monkeypatch) -> list[str]:
    """Modules that call a body's own `step` (PointMassReach, DMCEnv) while the test runs."""
    seen: list[str] = []
    for cls in (PointMassReach, DMCEnv):
        original = cls.step

        def step(self, action, _original=original):
            seen.append(sys._getframe(1).f_globals["__name__"])
            return _original(self, action)

        monkeypatch.setattr(cls, "step", step)
    return seen


def test_the_point_mass_fit_of_F_steps_through_the_wrapper(callers) -> None:
    from rwm_lab.agents.pointmass import collect_transitions

    collect_transitions(150.0, 25.0, 40, 0.3, seed=0)
    assert set(callers) == {"rwm_lab.envs.perturbed"}


def test_trainer_evaluations_and_the_session_step_through_the_wrapper(callers) -> None:
    from rwm_lab.config.scene import load_scene
    from rwm_lab.sim.run import run
    from rwm_lab.sim.session import Session
    from rwm_lab.training import dagger

    class Still:
        def act(self, obs):
            return np.zeros(6)

    env = PerturbedEnv(DMCEnv("walker", "walk", action_repeat=2))
    dagger.evaluate(Still(), env, 1, 5, 0)
    assert callers == ["rwm_lab.envs.perturbed"] * 5
    session = Session(load_scene("pointmass-gains"))  # its agent fits F (wrapped steps too)
    callers.clear()
    run(session, 5)
    assert callers == ["rwm_lab.envs.perturbed"] * 5
