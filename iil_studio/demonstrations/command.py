"""``iil-studio expert``: train a PPO teacher on a task and record its demonstrations.

Writes ``DIR/<env>.npz`` (the demonstrations, see :mod:`iil_studio.demonstrations`),
``DIR/<env>-teacher.zip`` (the SB3 model) and ``DIR/<env>-teacher-vecnormalize.pkl`` (its
observation statistics), where ``<env>`` is the task's dense base environment, and prints
the metadata. Every output path is checked before training starts, and the teacher is saved
as soon as it is trained, so a failure later does not cost the training. ``--teacher ZIP``
records from a saved teacher instead of training one, e.g. to record more transitions for
the paper's amount-of-data study (section 4.4.5), or from a model of your own: any saved
Stable-Baselines3 PPO, A2C, TRPO, SAC, TD3, DDPG or TQC model, with its ``VecNormalize``
statistics beside it or given by ``--teacher-stats``, or ``--teacher-raw-observations`` for one
trained without them.

Shipped demonstrations (``iil_studio/data/demonstrations/<env>.npz``, found by
:func:`iil_studio.demonstrations.bundled_demonstrations`) are made by recording into a
scratch folder and copying only the ``.npz`` there, e.g.
``iil-studio expert --env Hopper-v5 --out /tmp/hopper`` then
``cp /tmp/hopper/Hopper-v5.npz iil_studio/data/demonstrations/``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from iil_studio.cli import UserError, check_output, count_int, positive_int, seed_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``iil-studio expert``."""
    p.add_argument("--env", required=True, metavar="ENV", help="task id, e.g. Hopper-v5 or iil_studio/HopperSparse-v0 "
                   "(a sparse variant trains and records in its dense base env)")
    p.add_argument("--steps", type=positive_int, default=None, metavar="N", help="teacher training steps (default: the task's)")
    p.add_argument("--transitions", type=positive_int, default=10_000, metavar="M", help="expert transitions M to record (default 10000)")
    p.add_argument("--seed", type=seed_int, default=0, metavar="S", help="seed of training and recording (default 0)")
    p.add_argument("--out", type=Path, default=Path("demonstrations"), metavar="DIR", help="output folder (default ./demonstrations)")
    p.add_argument("--eval-episodes", type=positive_int, default=10, metavar="E",
                   help="episodes of the teacher's return evaluation (default 10)")
    p.add_argument("--eval-every", type=count_int, default=50_000, metavar="N",
                   help="evaluate the teacher every N training steps and keep the best policy (default 50000; 0: keep the last)")
    p.add_argument("--teacher", type=Path, default=None, metavar="ZIP",
                   help="record from this saved SB3 model .zip (PPO, A2C, TRPO, SAC, TD3, DDPG or TQC) instead of "
                        "training ('bundled': the one that ships for ENV)")
    stats = p.add_mutually_exclusive_group()
    stats.add_argument("--teacher-stats", type=Path, default=None, metavar="PKL",
                       help="the teacher's VecNormalize statistics (default: the -vecnormalize.pkl beside its zip)")
    stats.add_argument("--teacher-raw-observations", action="store_true",
                       help="the teacher was trained on raw observations, without VecNormalize")
    p.add_argument("--threads", type=positive_int, default=1, metavar="T",
                   help="PyTorch threads (default 1: small MLPs train fastest on one thread)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Train (or load) the teacher, record, save and print the metadata."""
    import torch

    from iil_studio.demonstrations import save_demonstrations
    from iil_studio.demonstrations.teacher import load_teacher, record_demonstrations, teacher_files, train_teacher
    from iil_studio.tasks import get_task

    spec = get_task(args.env)
    if args.teacher is not None and args.steps is not None:
        raise UserError("--steps trains a new teacher; leave it out with --teacher")
    if args.teacher is None and (args.teacher_stats is not None or args.teacher_raw_observations):
        raise UserError("--teacher-stats and --teacher-raw-observations describe a saved teacher; give it with --teacher")
    demos_path = args.out / f"{spec.base_env}.npz"
    outputs = [demos_path, *(teacher_files(args.out, spec.base_env) if args.teacher is None else ())]
    # Before training and recording, not after: an unwritable output would lose them.
    check_output(args.out, "--out", folder=True)
    for path in outputs:
        check_output(path, "--out")
    torch.set_num_threads(args.threads)
    written: list[Path] = []
    if args.teacher is not None:
        if str(args.teacher) == "bundled":
            from iil_studio.demonstrations import bundled_teacher

            if args.teacher_stats is not None or args.teacher_raw_observations:
                raise UserError("the bundled teacher normalises with the statistics that ship beside it; "
                                "leave out --teacher-stats and --teacher-raw-observations")

            args.teacher = bundled_teacher(spec.base_env)
        teacher = load_teacher(args.teacher, spec.base_env, stats=args.teacher_stats,
                               raw_observations=args.teacher_raw_observations)
    else:
        log = None if args.quiet else (lambda line: print(line, flush=True))
        teacher = train_teacher(spec.env_id, args.steps, seed=args.seed, progress_bar=not args.quiet,
                                eval_every=args.eval_every or None, log=log)
        args.out.mkdir(parents=True, exist_ok=True)
        written += teacher.save(args.out)  # the costly part, kept even if recording fails
    demos = record_demonstrations(teacher, args.transitions, seed=args.seed, eval_episodes=args.eval_episodes,
                                  task=spec.env_id)
    args.out.mkdir(parents=True, exist_ok=True)
    written.append(save_demonstrations(demos, demos_path))
    print(json.dumps(demos.metadata, indent=2))
    for path in written:
        print(f"wrote {path}")
    return 0
