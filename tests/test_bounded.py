"""Controllers bounded by construction: the usable range, anti-windup, the divergence guard,
3,000 continuous steps of every scene, and one episode-end rule for record, panel and study."""

import numpy as np
import pytest
import torch

from rwm_lab.config.scene import available_scenes, load_scene
from rwm_lab.core.controllers import (
    BoundedController,
    IdentifyController,
    JacobianController,
    RWMConfig,
    RWMController,
    Transition,
    usable_range,
)
from rwm_lab.sim.run import run
from rwm_lab.sim.session import Session

BOUND = 1.0


def test_usable_range_keeps_the_executed_action_in_bounds():
    a0 = np.array([-5.0, -2.0, -0.5, 0.0, 1.5, 3.0], dtype=np.float32)
    low, high = usable_range(a0, 2.0)
    assert np.all(low >= -4.0) and np.all(high <= 4.0) and np.all(low <= high)
    for ac in (low, high, 0.5 * (low + high)):
        executed = np.clip(a0, -2, 2) + ac
        assert np.all(np.abs(executed) <= 2.0 + 1e-6)
    np.testing.assert_allclose(np.clip(a0, -2, 2) + low, -2.0)  # the whole range is reachable
    np.testing.assert_allclose(np.clip(a0, -2, 2) + high, 2.0)


class _Huge:
    name, needs_grad, needs_jacobian = "huge", False, False

    def __init__(self, value):
        self.value = torch.tensor(value)

    def act(self, z):
        return self.value

    def update(self, tr):
        pass

    def reset(self):
        pass

    def state(self):
        return None

    def load_state(self, s):
        pass


def test_the_projection_and_a_runaway_output():
    c = BoundedController(_Huge([3.0, -1.0]), bound=2.0, guard=5.0)
    ac = c.act(torch.zeros(1), torch.tensor([1.0, 0.5]))
    torch.testing.assert_close(ac, torch.tensor([1.0, -1.0]))  # a0 + a_c = 2 at most
    assert c.resets == 0 and c.event is None
    c = BoundedController(_Huge([11.0, 0.0]), bound=2.0, guard=5.0)
    c.act(torch.zeros(1), torch.zeros(2))
    assert c.resets == 1 and "runaway" in c.event


def saturating_plant(steps, controller, gain=0.2, off_after=None):
    """z' = 0.8 z + G clip(a0 + a_c): a0 = 0.6 on both actuators wants z = 3; with G = 0.2 the
    correction that would cancel it (a_c = 2.4) lies beyond the bound 1: it saturates."""
    A = 0.8 * torch.eye(2)
    F = lambda z, a: z @ A.T + a
    z = torch.zeros(2)
    raws, acs, errors = [], [], []
    for t in range(steps):
        g_now = 1.0 if off_after is not None and t >= off_after else gain
        a0 = torch.full((2,), 0.6)
        ac = controller.act(z, a0)
        on_a0 = getattr(controller.inner, "acts_on_a0", False)  # the raw output, as acted on
        raw = controller.inner.act(*((z, torch.clamp(a0, -BOUND, BOUND)) if on_a0 else (z,)))
        raws.append(raw.numpy().copy())
        acs.append(ac.numpy().copy())
        executed = torch.clamp(torch.clamp(a0, -BOUND, BOUND) + ac, -BOUND, BOUND)
        z_next = A @ z + g_now * executed
        zhat = F(z, a0)
        e = z_next - zhat
        grad = -2.0 * e  # dL/da0 with dF/da = I
        controller.update(Transition(z, a0, z_next, grad, torch.eye(2), e, False))
        errors.append(float((e**2).mean()))
        z = z_next
    return np.array(raws), np.array(acs), np.array(errors)


def _controllers():
    F = lambda z, a: 0.8 * z + a
    yield "rwm-sgd", RWMController(RWMConfig(2, 2, (32, 32), lr=0.3, optimizer="sgd", leak=0.01), F)
    yield "rwm-adam", RWMController(RWMConfig(2, 2, (64, 64), lr=3e-4), F)
    yield "rwm-h3", RWMController(RWMConfig(2, 2, (32, 32), lr=3e-4, horizon=3), F)
    yield "rwm-batch", RWMController(RWMConfig(2, 2, (32, 32), lr=3e-4, update_every=4), F)
    yield (
        "rwm-gn",
        RWMController(
            RWMConfig(2, 2, (32, 32), lr=0.01, optimizer="sgd", precondition="gauss-newton"), F
        ),
    )
    yield "jacobian", JacobianController(2, eta=0.5, leak=0.0)
    yield "jacobian-gn", JacobianController(2, eta=0.5, mode="gauss-newton", leak=0.0)
    yield "identify", IdentifyController(2, BOUND)


@pytest.mark.parametrize("name", [n for n, _ in _controllers()])
def test_a_saturating_correction_does_not_wind_up(name):
    """The correction the perturbation asks for is beyond what the action can do: a_c goes to
    the end of its range and stays there (it does not integrate the error it cannot correct),
    and once the perturbation is gone it is back within a few hundred steps."""
    inner = dict(_controllers())[name]
    c = BoundedController(inner, bound=BOUND)
    steps, off = 1500, 1000
    raws, acs, errors = saturating_plant(steps, c, off_after=off)
    low, high = usable_range(np.full(2, 0.6, np.float32), BOUND)
    assert np.all(acs >= low - 1e-6) and np.all(acs <= high + 1e-6)
    assert acs[off - 100 : off, :].min() > high.min() - 0.05  # saturated at the end of range
    # no windup: the raw output never ran far past the range, and it recovers after OFF
    assert np.abs(raws).max() < 2.0 * (high.max() + 1.0), np.abs(raws).max()
    assert c.resets == 0
    assert errors[-200:].mean() < 0.05 * errors[off : off + 5].mean(), (
        errors[off : off + 5].mean(),
        errors[-200:].mean(),
    )


def test_the_guard_restores_the_last_good_state_not_zeros():
    inner = RWMController(RWMConfig(2, 2, (32, 32), lr=0.3, optimizer="sgd"))
    c = BoundedController(inner, bound=BOUND, good_after=200)
    saturating_plant(700, c, gain=0.5)  # a good state was taken at 200 and confirmed at 400
    good = {k: v.clone() for k, v in c._good.items()}
    z = torch.zeros(2)
    assert float(c.inner.act(z).abs().max()) > 0.05  # it has learned something
    with torch.no_grad():
        inner.net[-1].bias.fill_(float("nan"))
    ac = c.act(z, torch.full((2,), 0.6))
    assert c.resets == 1 and "non-finite" in c.event and torch.isfinite(ac).all()
    assert all(torch.equal(good[k], v) for k, v in inner.net.state_dict().items())
    assert float(ac.abs().max()) > 0.05  # the adapted state, not the initial a_c ~ 0


SCENES = sorted(available_scenes())
CHEAP_PLANNER = [
    "agent.mppi.samples=2",
    "agent.mppi.iterations=1",
    "agent.mppi.horizon=2",
    "agent.mppi.knots=2",
]
"""MPPI at its cheapest (a few ms an agent step instead of ~300): 3,000 steps in seconds."""


@pytest.mark.slow
@pytest.mark.parametrize("scene_name", SCENES)
def test_every_scene_runs_3000_steps_bounded_without_guard_events(scene_name):
    """The scene's default controller, its default perturbation ON from the first step
    (offset_steps = 0), 3,000 agent steps in one continuous run (episodes end and restart)."""
    scene = load_scene(scene_name, ["perturbation.offset_steps=0"])
    if scene.agent.kind == "mppi":  # the controller is what is tested: the cheapest planner
        scene = load_scene(scene_name, ["perturbation.offset_steps=0", *CHEAP_PLANNER])
    session = Session(scene, seed=0)
    bound = session.env.action_bound
    worst, on = [0.0], [0]

    def check(r):
        worst[0] = max(worst[0], float(np.abs(r.ac).max()))
        on[0] += r.perturbation_on

    assert run(session, 3000, [check]) == 3000
    assert worst[0] <= 2.0 * bound, worst[0]
    assert session.resets == 0, session.messages[-3:]
    assert on[0] >= 1000


def _ac_trace(records):
    return [(r.episode, r.episode_step, r.ac.tobytes(), r.resets) for r in records]


def test_the_episode_end_rule_is_the_same_in_record_panel_and_study(tmp_path):
    """One scene, one seed, 450 steps over two episode ends: the recording's loop, the panel's
    runner and the study's trace step the same controller through the same rule (the adapted
    weights carry over the episode end; a_c at an episode's first step is not the initial)."""
    from rwm_lab.panel.runner import LabRunner
    from rwm_lab.sinks.record import RerunRecorder
    from rwm_lab.studies.traces import Trace

    sets = ["env.episode_steps=200", "perturbation.offset_steps=0", "agent.fit_steps=1000"]
    scene = load_scene("pointmass-aftereffect", sets)
    steps = 450

    rec_records: list = []
    s = Session(scene, seed=3)
    recorder = RerunRecorder(tmp_path / "r.rrd", s.scene, s.env.actuator_names)
    run(s, steps, [recorder, rec_records.append])
    recorder.close()

    panel_records: list = []
    runner = LabRunner(Session(scene, seed=3), playing=False)
    runner.sinks.append(panel_records.append)
    for _ in range(steps):
        runner._step_once()  # the panel loop's step (through run), without its thread

    study_records: list = []
    Trace.collect(Session(scene, seed=3), steps, [study_records.append])

    a, b, c = (_ac_trace(x) for x in (rec_records, panel_records, study_records))
    assert a == b == c
    starts = [r for r in rec_records if r.episode_step == 0 and r.episode > 0]
    assert len(starts) == 2
    initial = Session(scene, seed=3).step().ac
    for r in starts:  # carried over: the adapted a_c, not a reset one
        assert not np.allclose(r.ac, initial, atol=1e-4)
