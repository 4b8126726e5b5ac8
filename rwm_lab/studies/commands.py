"""What the studies' subcommands of `rwm-lab` run: each takes its options dataclass
(`studies.options`), checks the scene, the conditions, the seeds and the output folder before
any work, and returns the exit status. A user error raises (UsageError, SceneError,
ConditionError): the command line's one error boundary reports it in one line.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from rwm_lab.config.options import UsageError, parse_seeds, refuse_unused
from rwm_lab.config.process import configure_process
from rwm_lab.config.program import os_message
from rwm_lab.config.scene import available_scenes, check_seed, load_scene
from rwm_lab.sim.conditions import condition_names, on_scene
from rwm_lab.sim.families import family_of
from rwm_lab.studies.options import BENCH_UNTRAINED


def load(opts):
    """The options' scene with its overrides, then the process set up (a bad scene costs no
    torch import)."""
    scene = load_scene(opts.scene, opts.overrides)
    configure_process()
    return scene


def check_out_dir(path: Path) -> None:
    """UsageError unless `path` is (or can be made) a folder we can write in."""
    from rwm_lab.sinks.record import check_destination

    try:
        if path.exists() and not path.is_dir():
            raise NotADirectoryError(20, "is not a folder; accepted: a results folder", str(path))
        check_destination(path / "probe.tmp", overwrite=True)
    except OSError as exc:
        raise UsageError(os_message(exc)) from None


def preflight(scene, seeds: list[int]) -> None:
    """Seeds, lists against the environment and (locomotion) the checkpoint, before a study."""
    from rwm_lab.sim.preflight import build_session, check_env

    for seed in seeds:
        check_seed(seed)
    if family_of(scene).reaching:
        check_env(scene, seeds[0])
    else:
        build_session(scene, seed=seeds[0])


def _seeds(opts, scene) -> list[int]:
    """--seeds, else --seed, else the scene's."""
    if getattr(opts, "seeds", None):
        return list(opts.seeds)
    return [opts.seed if opts.seed is not None else scene.run.seed]


def protocol_steps(scene) -> int:
    """The fewest agent steps in which the step protocol sees one complete cycle: the offset,
    the longest ON period and the 51 OFF steps a cycle needs (`studies.experiment`)."""
    p = scene.perturbation
    return p.offset_steps + max(p.on_steps, p.on_steps_max) + 51


def check_protocol(scene, steps: int) -> None:
    """UsageError unless `steps` runs at least one complete cycle of the step protocol (a
    shorter run has no cycle to normalise: a table of NaN)."""
    p = scene.perturbation
    if p.mode == "drift":
        return
    off = p.off_steps or p.on_steps
    if p.mode == "off" or off <= 50:
        raise UsageError(
            f"scene {scene.name!r}: perturbation.mode = {p.mode!r}, off_steps = {p.off_steps}: "
            "the step protocol needs ON periods and OFF periods of more than 50 steps; accepted: "
            "a scene with a step schedule (e.g. walker-step)"
        )
    need = protocol_steps(scene)
    if steps < need:
        raise UsageError(
            f"--steps {steps}: one complete ON/OFF cycle of {scene.name!r} needs {need} steps "
            f"(offset {p.offset_steps} + ON {max(p.on_steps, p.on_steps_max)} + 51 OFF); "
            f"accepted: --steps >= {need}"
        )


def check_density_steps(scene, steps: int) -> None:
    """UsageError unless `steps` holds an ON and an OFF step of the scene's schedule (the
    density compares the two; drift is ON throughout)."""
    p = scene.perturbation
    if p.mode == "drift":
        return
    if p.mode == "off":
        raise UsageError(
            f"scene {scene.name!r}: perturbation.mode = 'off' has no perturbed steps; accepted: "
            "a scene with a perturbation schedule (or --set perturbation.mode=step)"
        )
    need = p.offset_steps + 1 if p.offset_steps else max(p.on_steps, p.on_steps_max) + 1
    if steps < need:
        raise UsageError(
            f"--steps {steps} would hold no OFF or no ON period of {scene.name!r} (OFF for its "
            f"first {p.offset_steps} steps, then ON for {max(p.on_steps, p.on_steps_max)}); "
            f"accepted: --steps >= {need}"
        )


def experiment(opts) -> int:
    scene = load(opts)
    family = family_of(scene)
    refuse_unused(opts, family.name, f"{scene.name!r}, a {family.name} scene (its after-effect "
                  "protocol runs fixed trials on one --seed)")  # fmt: skip
    if not family.reaching:
        check_protocol(scene, opts.steps or scene.run.steps)
    if opts.controllers is not None:
        conditions = on_scene(scene, opts.controllers)
    else:
        runnable = condition_names(scene)
        conditions = [c for c in family.experiment_conditions if c in runnable]
    seeds = _seeds(opts, scene)
    preflight(scene, seeds)  # every check first: the out-dir's check makes the folder
    check_out_dir(opts.out_dir)
    if not family.reaching:
        from rwm_lab.studies.protocol import run_step_protocol

        return run_step_protocol(scene, conditions, seeds, opts.steps or scene.run.steps,
                                 opts.out_dir, opts.reuse, opts.unperturbed_steps)  # fmt: skip
    from rwm_lab.studies.aftereffect import run_experiment

    run_experiment(scene, conditions, opts.seed, opts.out_dir)
    return 0


def density(opts) -> int:
    scene = load(opts)
    conditions = on_scene(scene, opts.controllers)
    from rwm_lab.studies.density import run_density

    seed = opts.seed if opts.seed is not None else scene.run.seed
    check_density_steps(scene, opts.steps or scene.run.steps)
    preflight(scene, [seed])  # every check first: the out-dir's check makes the folder
    check_out_dir(opts.out_dir)
    try:
        run_density(scene, conditions, opts.steps or scene.run.steps, seed, opts.out_dir)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return 0


def sweep(opts) -> int:
    from rwm_lab.studies.sweep import run_sweep

    if opts.address:  # before anything is built: Ray itself would retry for minutes
        from rwm_lab.studies.ray_pool import check_address

        try:
            check_address(opts.address)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    scene = load(opts)
    conditions = on_scene(scene, opts.controllers or family_of(scene).default_conditions)
    if not family_of(scene).reaching:  # the step protocol's table needs a complete cycle
        check_protocol(scene, opts.steps or scene.run.steps)
    try:
        return run_sweep(opts.scene, list(opts.overrides), conditions, _seeds(opts, scene),
                         list(opts.grid), opts.steps, opts.out_dir, address=opts.address,
                         workers=opts.workers, ray_temp_dir=opts.ray_temp_dir,
                         progress=not opts.no_progress)  # fmt: skip
    except ValueError as exc:  # SceneError, an unknown condition, a bad --grid
        raise UsageError(str(exc)) from None


def bench(opts) -> int:
    labels = opts.controllers.labels if opts.controllers is not None else None
    scenes = [s.strip() for s in opts.scenes.split(",") if s.strip()]
    known = available_scenes()
    for name in scenes:  # before any torch import or session
        if name != BENCH_UNTRAINED and name not in known:
            raise UsageError(
                f"--scenes: unknown scene {name!r}; accepted: {', '.join(known)} "
                f"(or {BENCH_UNTRAINED})"
            )
        if labels is not None:
            on_scene(load_scene(known.get(name, known["walker-step"])), labels)
            if name == BENCH_UNTRAINED and "online" in labels:
                raise UsageError(f"condition 'online' needs a trained agent, not {name}")
    if not scenes:
        raise UsageError(f"--scenes: no scene; accepted: {', '.join(known)}")
    configure_process()
    from rwm_lab.studies.bench import run_bench, run_breakdown, update_times

    if opts.update_times:
        update_times(opts.repeats)
    elif opts.breakdown:
        run_breakdown(scenes, opts.steps, opts.repeats)
    else:
        run_bench(scenes, opts.steps, opts.repeats, labels)
    return 0


# ---- the study programs -----------------------------------------------------------------------


def humanoid_episodes(opts) -> int:
    configure_process()
    from rwm_lab.studies.humanoid import cmd_episodes

    return cmd_episodes(opts)


def humanoid_long(opts) -> int:
    configure_process()
    from rwm_lab.studies.humanoid import cmd_long

    return cmd_long(opts)


def humanoid_models(opts) -> int:
    configure_process()
    from rwm_lab.studies.humanoid_models import cmd_models

    return cmd_models(opts)


def humanoid_combine(opts) -> int:
    from rwm_lab.studies.humanoid import cmd_combine

    return cmd_combine(opts)


def strength(opts) -> int:
    from rwm_lab.studies.options import STRENGTH_CONTROLLERS, STRENGTH_SEEDS

    configure_process()
    from rwm_lab.studies.strength import run

    seeds = list(opts.seeds) if opts.seeds else parse_seeds(STRENGTH_SEEDS)
    controllers = opts.controllers.labels if opts.controllers else list(STRENGTH_CONTROLLERS)
    return run(opts, seeds, controllers)


def theory(opts) -> int:
    configure_process()
    from rwm_lab.studies.theory import measure, plot

    result = measure(opts.scene, opts.steps, list(opts.overrides), opts.seed)
    opts.out_dir.mkdir(parents=True, exist_ok=True)
    s = result["summary"]
    png = opts.out_dir / f"{s['scene']}-theory.png"
    plot(result, png)
    (opts.out_dir / f"{s['scene']}-theory.json").write_text(json.dumps(s, indent=2) + "\n")
    print(json.dumps(s, indent=2))
    print(f"figure: {png}")
    return 0


def onoff(opts) -> int:
    from rwm_lab.studies.onoff import report

    for folder in opts.folders:
        print(report(folder))
    return 0


def soak(opts) -> int:
    from rwm_lab.studies.soak import soak as run_soak

    if opts.out is None:
        with tempfile.TemporaryDirectory() as d:
            run_soak(opts.scene, opts.steps, Path(d) / "soak.rrd", list(opts.overrides))
    else:
        run_soak(opts.scene, opts.steps, opts.out, list(opts.overrides))
    return 0


def panel_bench(opts) -> int:
    configure_process()
    from rwm_lab.studies.panel_bench import run

    return run(opts)


def replay_bench(opts) -> int:
    configure_process()
    from rwm_lab.studies.replay_bench import run

    return run(opts)


def export(opts) -> int:
    from rwm_lab.sinks.readback import RecordingError, load_recording
    from rwm_lab.studies.export import check_out, export_page

    try:
        check_out(opts.out, opts.overwrite)
        rec = load_recording(opts.recording)
        configure_process()
        info = export_page(rec, opts.out, opts.overwrite)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(os_message(exc)) from None
    print(f"wrote {opts.out}/index.html: {len(info['frame_steps'])} frames of steps "
          f"{info['caption']['steps']} (serve the folder, e.g. `python -m http.server "
          f"--directory {opts.out}`, and open it)")  # fmt: skip
    return 0


def video(opts) -> int:
    from rwm_lab.studies.video import video as render

    return render(opts)
