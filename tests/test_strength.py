"""The strength curve's numbers from a sweep's traces (synthetic traces: the arithmetic)."""

import json

import numpy as np

from rwm_lab.studies import strength
from rwm_lab.studies.sweep import aggregate, grid_points, parse_grid
from rwm_lab.studies.traces import as_trace, save_trace


def _trace(on_reward: float, off_reward: float, cycles: int = 2, n: int = 100) -> dict:
    """OFF offset, then `cycles` of n ON / n OFF steps with constant rewards."""
    reward, on, cycle = [np.full(n, off_reward)], [np.zeros(n, bool)], [np.full(n, -1)]
    for k in range(cycles):
        reward += [np.full(n, on_reward), np.full(n, off_reward)]
        on += [np.ones(n, bool), np.zeros(n, bool)]
        cycle += [np.full(2 * n, k)]
    r = np.concatenate(reward)
    err = np.where(np.concatenate(on), 2.0, 1.0)
    return {
        "reward": r, "latent_error": err, "ac_norm": np.zeros_like(r), "on": np.concatenate(on),
        "cycle": np.concatenate(cycle), "wall_s": np.float64(1.0),
    }  # fmt: skip


def test_the_curve_reads_the_on_reward_and_the_normalised_numbers(tmp_path):
    from rwm_lab.config.scene import load_scene

    points = grid_points(parse_grid([strength.GRID]))
    np.testing.assert_allclose([strength.mean_gain(p) for p in points], [1.0, 0.6, 0.45, 0.25])
    scene = load_scene("walker-step")
    summary = {"points": []}
    for i, point in enumerate(points[:2]):
        drop = 0.05 if i == 0 else 1.0  # the harmless point: No Adaptation barely drops
        by_cond, traces = {}, {}
        for cond, on_reward in (("none", 2.0 - drop), ("rwm", 2.0 - drop / 4)):
            traces[cond] = {}
            for seed in (0, 1):
                key = f"p{i}-{cond}-{seed}"
                result = _trace(on_reward + 0.01 * seed, 2.0)
                save_trace(tmp_path / f"{key}.npz", result, key, {"seed": seed})
                by_cond.setdefault(cond, {})[seed] = result
                traces[cond][str(seed)] = key
        table = json.loads(json.dumps(aggregate(scene, by_cond), default=float))
        summary["points"].append({"grid": point, "traces": traces, "conditions": table})
    rows = strength.curve(summary, tmp_path)
    harmless, damaging = rows
    assert abs(damaging["conditions"]["none"]["reward_on"][0] - 1.005) < 1e-9  # seeds' mean
    assert damaging["conditions"]["none"]["reward_off"][0] == 2.0
    norm = damaging["conditions"]["rwm"]["norm_reward_on"]
    assert abs(norm[0] - 0.75) < 0.02 and norm[1] <= norm[0] <= norm[2]
    # below the rule's drop (0.2 per step) no cycle counts: no normalised value, all excluded
    assert (
        harmless["conditions"]["rwm"]["norm_reward_on"][0]
        != harmless["conditions"]["rwm"]["norm_reward_on"][0]
    )  # nan
    assert harmless["conditions"]["rwm"]["cycles_counted"] == 0
    assert harmless["conditions"]["rwm"]["cycles_excluded"] == 4
    png = tmp_path / "curve.png"
    strength.plot(rows, ["none", "rwm"], [0, 1], png)
    assert png.stat().st_size > 10_000
    assert as_trace(_trace(1.0, 2.0)).reward.size == 500


def test_on_off_reads_an_experiments_traces(tmp_path):
    from rwm_lab.studies import onoff

    for seed, on_reward in ((0, 1.0), (1, 1.5)):
        np.savez(
            tmp_path / f"walker-step-seed{seed}-none.npz", digest="x", **_trace(on_reward, 2.0)
        )
    (tmp_path / "walker-step-protocol.json").write_text("{}")  # other files are ignored
    table = onoff.read_folder(tmp_path)
    assert list(table) == ["none"] and sorted(table["none"]) == [0, 1]
    r = onoff.on_off(table["none"])
    assert r["seeds"] == 2 and abs(r["on"][0] - 1.25) < 1e-12 and r["off"][0] == 2.0
    assert r["on"][1] == 1.0 and r["on"][2] == 1.5  # a resample is one seed or both
