"""Motor-learning measures: the two-state fit, reaches to half, savings, error-clamp retention,
the curl force field and the classroom scenes that use them."""

import itertools
import json

import numpy as np
import pytest

from rwm_lab.config.scene import PerturbationConfig, load_scene
from rwm_lab.core.perturb import Perturbation
from rwm_lab.core.two_state import HUMAN, fit_two_state, simulate
from rwm_lab.envs.pointmass import PointMassReach
from rwm_lab.sim.session import Session
from rwm_lab.sinks.reaches import ReachSeries, motor_summary, retention, savings, summarise

PHASES = np.array(["baseline"] * 16 + ["perturbed"] * 64 + ["washout"] * 32)


def test_two_state_fit_recovers_known_rates_with_intervals():
    true = np.array([0.8, 0.15, 0.99, 0.02])
    err = simulate(true, (PHASES == "perturbed") * 22.0)[0]
    noisy = err + np.random.default_rng(1).normal(0, 1.0, len(err))
    fit = fit_two_state(noisy, PHASES, n_boot=40)
    for name, value in zip(("Af", "Bf", "As", "Bs"), true):
        lo, hi = fit[f"{name}_ci"]
        assert lo <= fit[name] <= hi
        assert abs(fit[name] - value) < 0.1 * max(value, 0.2) + 0.05
    assert fit["Af"] < fit["As"] and fit["Bf"] > fit["Bs"]
    assert fit["rmse_deg"] < 1.5 and fit["human"] == HUMAN
    assert len(fit["curve_deg"]) == len(PHASES)
    json.dumps(fit)  # the summary JSON's two_state object


def test_clamp_reaches_update_on_zero_error_in_the_model():
    phases = np.array(["perturbed"] * 20 + ["clamp"] * 20)
    err, xf, xs = simulate(
        [0.8, 0.2, 0.99, 0.02], (phases == "perturbed") * 20.0, phases == "clamp"
    )
    x = xf + xs
    assert np.allclose(err[20:], -x[20:])  # the clamp shows -x(n)
    assert np.all(np.diff(xs[21:]) < 0)  # and both processes only decay
    assert xs[-1] / xs[21] == pytest.approx(0.99 ** (len(xs) - 22), rel=1e-9)


def test_reaches_to_half_is_none_when_never_reached():
    s = ReachSeries("none", np.r_[np.zeros(16), np.full(64, 22.0), np.zeros(32)], PHASES)
    m = summarise(s)
    assert m["reaches_to_half"] is None
    s2 = ReachSeries("rwm", np.r_[np.zeros(16), np.linspace(22, 0, 64), np.zeros(32)], PHASES)
    assert summarise(s2)["reaches_to_half"] == pytest.approx(
        34.0
    )  # first |e| below half the first 8 mean (20.8)


def test_savings_compares_the_two_exposures_on_one_threshold():
    phases = np.array(["baseline"] * 8 + ["perturbed"] * 30 + ["washout"] * 10 + ["perturbed"] * 30)
    cycles = np.array([-1] * 8 + [0] * 40 + [1] * 30)
    first = 20 * 0.9 ** np.arange(30)  # half after 7 reaches
    second = 20 * 0.7 ** np.arange(30)  # half after 2
    errors = np.r_[np.zeros(8), first, np.zeros(10), second]
    out = savings(ReachSeries("rwm", errors, phases, cycles))
    assert [e["reaches_to_half"] for e in out["exposures"]][1] < out["exposures"][0][
        "reaches_to_half"
    ]
    assert out["shows_savings"] is True and out["ratio"] > 1
    assert savings(ReachSeries("rwm", errors, phases)) is None  # cycles unknown


def test_retention_measures_the_decay_in_clamp_trials():
    x = 10 * 0.95 ** np.arange(32)
    phases = np.array(["baseline"] * 8 + ["perturbed"] * 16 + ["clamp"] * 32)
    errors = np.r_[np.full(8, 1.0), np.full(16, 3.0), 1.0 - x]
    out = retention(ReachSeries("rwm", errors, phases))
    assert out["decay_per_reach"] == pytest.approx(0.95, abs=1e-6)
    assert out["half_life_reaches"] == pytest.approx(np.log(0.5) / np.log(0.95), rel=1e-6)
    assert out["first_clamp_deg"] == pytest.approx(10.0)
    assert retention(ReachSeries("rwm", errors[:24], phases[:24])) is None
    m = motor_summary(
        ReachSeries("rwm", np.r_[errors, np.ones(8)], np.r_[phases, ["washout"] * 8]), n_boot=5
    )
    assert {"two_state", "savings", "retention"} <= set(m) and m["savings"] is None


def test_clamp_schedule_follows_each_real_on_period():
    cfg = PerturbationConfig(
        mode="rotation", offset_steps=10, on_steps=20, off_steps=30, clamp_steps=12, cycles=1
    )
    p = Perturbation(cfg, ("x", "y"), seed=0)
    states = [p.state(t) for t in range(100)]
    clamp = np.array([s.clamp for s in states])
    on = np.array([s.on for s in states])
    assert np.flatnonzero(clamp).tolist() == list(range(30, 42))
    assert not (clamp & on).any() and not clamp[60:].any()  # none after the last cycle


def test_curl_state_and_force_perpendicular_to_velocity():
    cfg = PerturbationConfig(mode="curl", curl=12.0, offset_steps=0, on_steps=5, off_steps=5)
    p = Perturbation(cfg, ("x", "y"), seed=0)
    assert p.state(0).curl == 12.0 and p.state(0).on and p.state(7).curl == 0.0
    env = PointMassReach()
    env.reset()
    env.data.qvel[:2] = (0.2, 0.0)
    env.curl = 12.0
    env.step(np.zeros(2))
    f = env.data.qfrc_applied[:2]
    v = env.data.qvel[:2]
    assert f[1] > 0 and abs(f[0]) < 0.2 * abs(f[1])  # +x motion pushed towards +y
    # perpendicular to the velocity it was computed from (the last physics step's: within 10 deg)
    assert abs(float(np.dot(f, v))) < 0.17 * np.linalg.norm(f) * np.linalg.norm(v)
    env.curl = 0.0
    env.step(np.zeros(2))
    assert np.all(env.data.qfrc_applied[:2] == 0)


@pytest.mark.parametrize("name", ["pointmass-savings", "pointmass-clamp", "pointmass-curl"])
def test_classroom_scenes_load_with_their_schedules(name):
    scene = load_scene(name)
    p = scene.perturbation
    total = p.offset_steps + p.on_steps * max(p.cycles, 1) + p.off_steps * (max(p.cycles, 1) - 1)
    assert scene.run.steps >= total and scene.env.kind == "pointmass"
    if name == "pointmass-savings":
        assert p.cycles == 2 and p.mode == "rotation"
    if name == "pointmass-clamp":
        assert 0 < p.clamp_steps < p.off_steps
    if name == "pointmass-curl":
        assert p.mode == "curl" and p.curl > 0


def test_session_clamp_steps_feed_the_update_zero_error():
    scene = load_scene(
        "pointmass-clamp",
        [
            "perturbation.offset_steps=0",
            "perturbation.on_steps=40",
            "perturbation.off_steps=40",
            "perturbation.clamp_steps=40",
            "agent.fit_steps=400",
        ],
    )
    s = Session(scene, controller="jacobian", seed=0)
    leak = scene.controller.jacobian_leak
    acs = []
    for _ in range(60):
        r = s.step()
        acs.append((r.clamp, r.ac.copy()))
    clamped = [ac for c, ac in acs if c]
    assert len(clamped) == 20
    for a, b in itertools.pairwise(clamped):  # only the leak acts: a_c <- (1 - leak) a_c
        np.testing.assert_allclose(b, (1 - leak) * a, rtol=1e-5, atol=1e-7)
