"""The studies' command lines: one frozen dataclass of options per subcommand of `rwm-lab`
(`experiment`, `density`, `sweep`, `bench`, `humanoid ...`, `strength`, `theory`, `onoff`,
`soak`, `panel-bench`), read by `config.options`; `STUDIES` is their command table.

This module imports no torch: `rwm-lab X --help` and a bad option cost no heavy import. The
functions that run them sit in `studies.commands` and the study modules.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from rwm_lab.config.check import MAX_STEPS, SEED, STEPS
from rwm_lab.config.options import Command, Seeds
from rwm_lab.config.scene import PROJECT_DIR
from rwm_lab.sim.conditions import HELP, Conditions

DEFAULT_SCENE = "pointmass-aftereffect"
RECORDINGS_DIR = PROJECT_DIR / "recordings"
BENCH_SCENES = ("pointmass-aftereffect", "walker-step", "humanoid-stand", "humanoid-walk")
BENCH_UNTRAINED = "walker-untrained"
"""`bench` only: walker-step with an untrained network of the walker's sizes (not a scene)."""

STRENGTH_CONTROLLERS = ("none", "rwm", "jacobian", "jacobian-gain", "rwm-paper")
"""`strength`'s default conditions."""
STRENGTH_SEEDS = "200-204"
"""`strength`'s default seeds: walker-step's evaluation seeds (scenes/walker-step.toml), never
used to choose a setting."""

DENSITY_CONDITIONS = Conditions("rwm")
HUMANOID_CONDITIONS = Conditions("none,rwm,jacobian")
HUMANOID_SEEDS = Seeds(range(20))

WORKERS = {"range": (1, 1024)}
LOCOMOTION = {"only": ("locomotion",)}
"""An option of the dm_control scenes' step protocol only (`config.options.refuse_unused`)."""
SET = {"flag": "--set", "append": True, "metavar": "KEY=VALUE"}


@dataclass(frozen=True)
class SceneOptions:
    """A scene, its overrides and its seed."""

    scene: str = field(default=DEFAULT_SCENE, metadata={"positional": True, "metavar": "SCENE"})
    """scene name (see `rwm-lab scenes`) or path to a scene .toml file"""
    overrides: tuple[str, ...] = field(default=(), metadata=SET)
    """override a scene value, e.g. --set controller.lr=1e-3 (repeatable; validated like the
    scene file)"""
    seed: int | None = field(default=None, metadata=SEED)
    """seed of env, perturbation schedule and controller, 0..2^32-1 (default: the scene's)"""


@dataclass(frozen=True)
class ExperimentOptions(SceneOptions):
    controllers: Conditions | None = None
    """comma-separated conditions to compare: {registry}. {form}. Default: rwm,none,jacobian
    (point mass) or none,rwm,rwm-paper,online (online only with a TD-MPC2 agent)"""
    steps: int | None = field(default=None, metadata={**STEPS, **LOCOMOTION})
    """dm_control scenes: agent steps per condition, at least one complete ON/OFF cycle
    (default: the scene's run.steps)"""
    reuse: Literal["no", "yes", "only"] = field(default="no", metadata=LOCOMOTION)
    """dm_control scenes: reuse traces already in --out-dir (yes: run the missing ones; only:
    report what exists, e.g. runs of several processes)"""
    unperturbed_steps: int = field(default=0, metadata={"range": (0, MAX_STEPS), **LOCOMOTION})
    """dm_control scenes: also run each condition this many agent steps with the perturbation
    off and report its reward relative to none (default 0: no)"""
    seeds: Seeds | None = field(default=None, metadata=LOCOMOTION)
    """dm_control scenes: comma-separated seeds or ranges (0-3,7); cycles of all seeds are
    pooled (default: --seed or the scene's)"""
    out_dir: Path = RECORDINGS_DIR
    """where the figure and summary go (default: recordings/)"""


@dataclass(frozen=True)
class DensityOptions(SceneOptions):
    controllers: Conditions = DENSITY_CONDITIONS
    """comma-separated conditions besides none (`rwm-lab conditions`): {names}; {form}
    (default rwm)"""
    steps: int | None = field(default=None, metadata=STEPS)
    """agent steps per controller (default: the scene's run.steps)"""
    out_dir: Path = RECORDINGS_DIR
    """where the figure and summary go (default: recordings/)"""


@dataclass(frozen=True)
class SweepOptions(SceneOptions):
    controllers: Conditions | None = None
    """comma-separated conditions (`rwm-lab conditions`): {names}; {form}; default:
    rwm,none,jacobian (point mass) or none,rwm (none is always added for dm_control)"""
    seeds: Seeds | None = None
    """seeds: a list with ranges, e.g. 0-3,7 (default: --seed or the scene's)"""
    grid: tuple[str, ...] = field(
        default=(), metadata={"append": True, "metavar": "SECTION.KEY=V1,V2,..."}
    )
    """a grid axis, e.g. --grid controller.lr=1e-3,3e-4 (repeatable: the product of all axes;
    values validated like --set; commas inside [...] belong to a value)"""
    steps: int | None = field(default=None, metadata=STEPS)
    """agent steps per task (default: the scene's run.steps)"""
    out_dir: Path = RECORDINGS_DIR / "sweep"
    """where traces, summary and figure go (default: recordings/sweep/)"""
    address: str | None = None
    """an existing Ray cluster, e.g. 10.0.0.5:6379 (default: a local Ray on 127.0.0.1 for this
    run)"""
    workers: int | None = field(default=None, metadata=WORKERS)
    """local Ray only: worker processes (default: one per core)"""
    ray_temp_dir: Path | None = None
    """local Ray only: its session folder (default: a fresh temporary one, removed)"""
    no_progress: bool = False
    """hide the progress bar"""


@dataclass(frozen=True)
class BenchOptions:
    steps: int = field(default=2000, metadata=STEPS)
    """agent steps per measurement"""
    repeats: int = field(default=3, metadata=STEPS)
    """interleaved repeats per controller (the best is reported)"""
    scenes: str = ",".join(BENCH_SCENES)
    """comma-separated scenes of `rwm-lab scenes` (default {bench_scenes}); also '{untrained}',
    not a scene: walker-step's body with an untrained network of the walker's sizes (no
    checkpoint needed)"""
    controllers: Conditions | None = None
    """comma-separated conditions to measure instead of the default set (none is always
    added): {names}; {form}"""
    breakdown: bool = False
    """instead: microseconds per agent step in each stage of the loop (environment, encoder,
    policy, F, controller, record, the rest), none and rwm, beside the bare loop"""
    update_times: bool = False
    """instead: the walker's TD-MPC2 pre-training update (batch 128, horizon 3) in fp32/bf16
    with SiLU/Mish, ms per update"""


# ---- the humanoid study -----------------------------------------------------------------------


@dataclass(frozen=True)
class HumanoidOptions:
    """What every humanoid study command takes."""

    scene: str = "humanoid-stand"
    """scene name or path"""
    overrides: tuple[str, ...] = field(default=(), metadata=SET)
    """scene override section.key=value (repeatable)"""
    seeds: Seeds = HUMANOID_SEEDS
    """seeds, a list with ranges, e.g. 0-19 or 100-129 (default 0-19)"""
    out: Path | None = None
    """JSON results file"""


@dataclass(frozen=True)
class HumanoidEpisodes(HumanoidOptions):
    variants: Conditions = HUMANOID_CONDITIONS
    """comma-separated conditions: {names} (optionally name[key=value;...])"""
    swap: str = ""
    """two actuator names exchanged while ON"""
    checkpoint: str = ""
    """world model (default: the scene's)"""


@dataclass(frozen=True)
class HumanoidLong(HumanoidOptions):
    variants: Conditions = HUMANOID_CONDITIONS
    """comma-separated conditions, as for `episodes`"""
    steps: int = field(default=5000, metadata=STEPS)
    """agent steps per seed"""
    figure: Path | None = None
    """PNG: falls and reward per seed"""
    checkpoint: str = ""
    """world model (default: the scene's)"""


@dataclass(frozen=True)
class HumanoidModels(HumanoidOptions):
    checkpoints: str = field(default="", metadata={"required": True})
    """comma-separated world-model files"""
    steps: int = field(default=10_000, metadata=STEPS)
    """agent steps of held-out rollouts"""


@dataclass(frozen=True)
class HumanoidCombine:
    files: tuple[str, ...] = field(default=(), metadata={"positional": True, "metavar": "FILE"})
    """JSON files written by `long --out`, each optionally FILE:VARIANTS (only those variants
    from it)"""
    variants: str = ""
    """keep only these (default: all)"""
    out: Path | None = None
    """JSON results file"""
    figure: Path | None = None
    """PNG: falls and reward per seed"""


# ---- the other study programs -----------------------------------------------------------------


@dataclass(frozen=True)
class StrengthOptions:
    out_dir: Path = Path("recordings/strength")
    """the sweep's traces, summary and the figure (default: recordings/strength)"""
    seeds: Seeds | None = None
    """seeds, a list with ranges (default: the evaluation seeds {evaluation_seeds})"""
    controllers: Conditions | None = None
    """comma-separated conditions (default: {strength_controllers})"""
    steps: int | None = field(default=None, metadata=STEPS)
    """agent steps per run (default: the scene's)"""
    workers: int | None = field(default=None, metadata=WORKERS)
    """local Ray workers (default: one per core)"""
    figure: Path | None = None
    """the figure (default: OUT_DIR/walker-strength.png)"""
    also: tuple[Path, ...] = field(default=(), metadata={"append": True, "metavar": "DIR"})
    """another sweep's OUT_DIR over the same grid: its conditions join the figure"""
    from_sweep: bool = False
    """only draw, from the sweep already in OUT_DIR (e.g. one run with --address)"""


@dataclass(frozen=True)
class TheoryOptions:
    scene: str = field(metadata={"positional": True, "metavar": "SCENE"})
    """scene name or .toml path"""
    steps: int = field(default=4000, metadata=STEPS)
    """agent steps (default 4000)"""
    seed: int | None = field(default=None, metadata=SEED)
    """seed (default: the scene's)"""
    overrides: tuple[str, ...] = field(default=(), metadata=SET)
    """scene override section.key=value (repeatable)"""
    out_dir: Path = Path("recordings")
    """output folder (default: recordings)"""


@dataclass(frozen=True)
class OnOffOptions:
    folders: tuple[Path, ...] = field(metadata={"positional": True, "metavar": "FOLDER"})
    """`rwm-lab experiment --out-dir` folders"""


@dataclass(frozen=True)
class SoakOptions:
    steps: int = field(default=1_000_000, metadata=STEPS)
    """agent steps (default 1M)"""
    scene: str = DEFAULT_SCENE
    """scene (default: the point mass's)"""
    out: Path | None = None
    """the .rrd (default: a temporary file)"""
    overrides: tuple[str, ...] = field(default=(), metadata=SET)
    """scene override section.key=value (repeatable)"""


@dataclass(frozen=True)
class ReplayBenchOptions:
    scenes: str | None = None
    """comma-separated scenes (default: every scene file)"""
    recordings: Path | None = None
    """folder of <scene>.rrd files (missing ones are recorded there; default: a new temporary
    folder)"""
    seconds: float = field(default=4.0, metadata={"range": (0.1, None)})
    """wall seconds per measurement"""


@dataclass(frozen=True)
class PanelBenchOptions:
    scenes: str | None = None
    """comma-separated scenes (default: every scene file, plus walker-untrained /
    humanoid-untrained where no scene file covers them)"""
    seconds: float = field(default=4.0, metadata={"range": (0.1, None)})
    """seconds per measurement"""
    repeats: int = field(default=10, metadata=STEPS)
    """RWM toggles for the latency"""
    demo: bool = False
    """only time the after-effect demo (RWM, then No Adaptation) on pointmass-aftereffect"""
    twin: bool = False
    """with --demo: also time RWM with its twin ticked"""
    max: bool = False
    """only compare Speed max with the loop alone (rwm-lab bench) on each scene"""
    memory: bool = False
    """only measure the server's memory over --cycles recordings, scene switches and tab
    connects (each flat within 5%: studies/panel_memory.py)"""
    cycles: int = field(default=100, metadata={"range": (1, 100_000)})
    """with --memory: repetitions of each"""


@dataclass(frozen=True)
class ExportOptions:
    recording: Path = field(metadata={"positional": True, "metavar": "FILE.rrd"})
    """a recording written by `rwm-lab record` (or the panel's Record button)"""
    out: Path = field(metadata={"required": True, "metavar": "DIR"})
    """the folder to write (index.html, viewer/); serve it with any static file server"""
    overwrite: bool = False
    """replace DIR if an earlier export wrote it"""


@dataclass(frozen=True)
class VideoOptions:
    recording: Path = field(metadata={"positional": True, "metavar": "FILE.rrd"})
    """a recording written by `rwm-lab record` (or the panel's Record button)"""
    out: Path = field(metadata={"required": True, "metavar": "FILE.mp4"})
    """the video to write (H.264, 30 frames per second of simulated time); an existing file
    is refused unless --overwrite"""
    overwrite: bool = False
    """replace an existing --out file"""
    width: int = field(default=640, metadata={"range": (16, 3840)})
    """frame width in pixels, even (default 640)"""
    height: int = field(default=480, metadata={"range": (16, 2160)})
    """frame height in pixels, even (default 480)"""
    no_progress: bool = False
    """hide the progress bar"""


# ---- the table --------------------------------------------------------------------------------

_C = "rwm_lab.studies.commands"
_FMT = {
    **HELP,
    "bench_scenes": ",".join(BENCH_SCENES),
    "untrained": BENCH_UNTRAINED,
    "evaluation_seeds": STRENGTH_SEEDS,
    "strength_controllers": ",".join(STRENGTH_CONTROLLERS),
}

HUMANOID = Command(
    help="the humanoid study: falls and reward per condition, long runs, world models",
    description="Humanoid study: falls and reward of each condition over episodes or one long "
    "run per seed on the scene's ON/OFF schedule, the world models' accuracy, and `long` "
    "results of several runs combined.",
    sub={
        "episodes": Command(
            "falls and reward per controller variant",
            f"{_C}:humanoid_episodes",
            HumanoidEpisodes,
            fmt=_FMT,
        ),
        "long": Command(
            "one long Session per seed over the ON/OFF schedule",
            f"{_C}:humanoid_long",
            HumanoidLong,
            fmt=_FMT,
        ),
        "models": Command(
            "world-model accuracy and perturbation visibility",
            f"{_C}:humanoid_models",
            HumanoidModels,
        ),
        "combine": Command(
            "`long` results of the same settings on other seeds as one",
            f"{_C}:humanoid_combine",
            HumanoidCombine,
        ),
    },
)

STUDIES: dict[str, Command] = {
    "experiment": Command(
        "reproduce an experiment and write its figures",
        f"{_C}:experiment",
        ExperimentOptions,
        "Point-mass scenes: the after-effect protocol (baseline -> perturbation -> washout), a "
        "learning-curve PNG and a JSON summary. dm_control scenes: the step protocol of the "
        "paper's section 5.3, per-cycle normalised ON reward and control error with "
        "bootstrapped 95% intervals, a per-cycle figure and a JSON summary.",
        fmt=_FMT,
    ),
    "density": Command(
        "trajectory density unperturbed / perturbed / perturbed with adaptation (the paper's "
        "figure 4B)",
        f"{_C}:density",
        DensityOptions,
        "Run No Adaptation and each controller on the scene's perturbation schedule (same "
        "seed) and histogram the scene's density axes: OFF steps of No Adaptation = "
        "unperturbed, ON steps = perturbed-<controller>. Writes a figure and a JSON summary "
        "with each condition's Bhattacharyya overlap with the unperturbed density.",
        fmt=_FMT,
    ),
    "sweep": Command(
        "conditions x seeds x grid points on Ray (local, or a cluster with --address)",
        f"{_C}:sweep",
        SweepOptions,
        "One Ray task per (condition, seed, grid point), each one Session through the lab's "
        "loop; the experiment's tables per grid point with 95% intervals over seeds (a "
        "bootstrap that resamples seeds), written as <scene>-sweep.json and <scene>-sweep.png. "
        "Each finished trace is stored in --out-dir/traces under a fingerprint of its settings "
        "and the lab's code: it is never rerun, and a killed sweep resumes. A task whose "
        "worker dies is retried once; a task that fails is reported with its settings and the "
        "rest goes on (exit status 1).",
        fmt=_FMT,
    ),
    "bench": Command(
        "measure agent steps per second per controller",
        f"{_C}:bench",
        BenchOptions,
        "Agent steps/s per condition (by default none, rwm variants, jacobian and, on "
        "walker-step, online), side by side in interleaved rounds, with ratios to none.",
        fmt=_FMT,
    ),
    "humanoid": HUMANOID,
    "strength": Command(
        "walker-step's reward against the mean actuator strength, per condition (a sweep)",
        f"{_C}:strength",
        StrengthOptions,
        "Walker-step under fixed weakened gains: a sweep over the mean gain with each "
        "condition, then a figure of reward against strength.",
        fmt=_FMT,
    ),
    "theory": Command(
        "Theorem 1's constants measured along a run of the scene",
        f"{_C}:theory",
        TheoryOptions,
        "Run the scene with Theorem 1's gauge on and write its constants per step (a figure "
        "and a JSON summary).",
    ),
    "onoff": Command(
        "mean ON and OFF reward per agent step of experiment folders, over seeds",
        f"{_C}:onoff",
        OnOffOptions,
    ),
    "soak": Command(
        "a long headless recording with its memory use measured",
        f"{_C}:soak",
        SoakOptions,
        "Record a long run to a .rrd and report the process's memory at the start and end.",
    ),
    "export": Command(
        "a folder that plays a recording in a browser with no Python and no network",
        f"{_C}:export",
        ExportOptions,
        "Write DIR/index.html: the run's 3-D view posed from the recorded physics state "
        "(viser's prebuilt client playing a .viser scene file at the simulated pace), the "
        "reward and latent-error curves and a caption of the scene, controller and "
        "perturbation. Serve DIR with any static file server (e.g. `python -m http.server "
        "--directory DIR`) and open it; nothing is fetched from the internet.",
    ),
    "video": Command(
        "render a recording offscreen into an .mp4 video",
        f"{_C}:video",
        VideoOptions,
        "Render FILE.rrd with MuJoCo's renderer on the CPU (Mesa's EGL, else OSMesa; "
        "MUJOCO_GL picks one) at 30 frames per second of simulated time: the body posed from "
        "the recorded physics state, the No-Adaptation twin as a grey ghost when recorded, and "
        "an overlay of the step, the controller, RWM on/off and the actuator gains.",
    ),
    "replay-bench": Command(
        "replay's frame rate per scene",
        f"{_C}:replay_bench",
        ReplayBenchOptions,
        "Frames per second drawn and received per client while the panel replays a recording "
        "at 1x, with 1 and with 3 clients, per scene (missing recordings are made first).",
    ),
    "panel-bench": Command(
        "the live panel's frame rate and latency per scene",
        f"{_C}:panel_bench",
        PanelBenchOptions,
        "The panel's messages per second, its top speed against the loop alone, and the "
        "latency of an RWM toggle, per scene.",
    ),
}


def alias(name: str, argv: list[str] | None = None) -> int:
    """`python -m rwm_lab.studies.X ARGS` = `rwm-lab X ARGS`: the same subcommand, options and
    error boundary."""
    import sys

    from rwm_lab.config.program import run_program

    argv = list(sys.argv[1:] if argv is None else argv)
    return run_program("rwm-lab", Command("", sub={name: STUDIES[name]}), [name, *argv])
