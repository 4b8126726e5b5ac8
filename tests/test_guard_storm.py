"""A divergence guard that storms pauses the adaptation (the panel's rule), says so once, and
is resumed by `Reset controller` or a new learning rate; recordings keep adapting as before.
The panel's messages count a repeat on its line instead of repeating it."""

from __future__ import annotations

from rwm_lab.config.scene import load_scene
from rwm_lab.panel.runner import GUARD_STORM, LabRunner
from rwm_lab.sim.session import Session

SMALL = ["controller.hidden=[64,64]", "agent.fit_steps=1000"]


def _storming(storm):
    s = Session(load_scene("pointmass-gains", SMALL))
    s.set_guard_storm(storm)
    s.apply("set_lr", lr=10.0)
    s.apply("set_gains", gains=[2.0, 0.0])
    for _ in range(600):
        s.step()
    return s


def test_a_guard_storm_pauses_adaptation_once_said_and_resumes():
    s = _storming(GUARD_STORM)
    c = s.controller
    n, _ = GUARD_STORM
    assert c.paused and c.paused.startswith(f"{n} divergence-guard events in")
    said = [m for m in s.messages if "divergence guard" in m]
    paused = [m for m in s.messages if "adaptation paused" in m]
    assert len(said) == n and len(paused) == 1, s.messages  # n events said, then one pause
    assert "Reset controller" in paused[0]
    resets = s.resets
    for _ in range(100):
        s.step()
    assert len(s.messages) == n + 1  # nothing more is said while paused
    assert s.resets >= resets
    s.apply("reset_controller")
    assert not s.controller.paused and s.controller.paused_events == 0
    s.controller.restore("test")  # one event after the reset does not pause again
    assert not s.controller.paused
    s.apply("set_lr", lr=3e-4)
    assert not s.controller.paused


def test_without_the_panel_rule_the_guard_keeps_adapting():
    s = _storming(None)
    assert not s.controller.paused
    assert sum("divergence guard" in m for m in s.messages) > GUARD_STORM[0]


def test_a_repeated_message_is_counted_on_its_line():
    s = Session(load_scene("pointmass-gains", SMALL))
    r = LabRunner(s)
    for _ in range(3):
        r.note("already recording to x.rrd")
    r.note("something else")
    r.note("already recording to x.rrd")
    texts = [t for t, _ in r.current_messages()]
    assert len(texts) == 3, texts
    assert texts[0].endswith("already recording to x.rrd (x3)")
    assert texts[1].endswith("something else") and not texts[2].endswith(")")
