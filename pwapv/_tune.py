"""`pwapv tune`: search the LMI hyperparameters (alpha, mu_i, eps_j) against the measured ROC.

This module is the command (`run_tune`); the work is in one module per job:

- `pwapv._tune_config`: the config file, its schema and checks (`TuneConfig`);
- `pwapv._tune_objective`: one trial, an SDP re-solved and its closed loop measured
  (`Objective`);
- `pwapv._tune_study`: the Optuna study, its journal, locks and worker processes, resume
  (`run_study`); `pwapv._tune_shared`: a study in a database, shared across hosts;
- `pwapv._tune_heldout`: the best trial against the thesis's parameters on K independent
  held-out sets, as paired differences (`compare_heldout`);
- `pwapv._tune_report`: report.md, trials.csv, the plots and summary.json (`write_outputs`).

Their public names are re-exported here. The CLI imports this module only when `pwapv tune`
runs, so the modules' imports of both halves and Optuna cost `pwapv --help` nothing.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from pwapv_contract import read_file
from pwapv_contract._lock import hold_output

from ._console import note, verbosity_of
from ._errors import EXIT_FAILURE
from ._outputs import check_study_folder
from ._tune_config import (
    base_synthesis_config as base_synthesis_config,
    check_run_counts as check_run_counts,
    eval_settings as eval_settings,
    EvalSet as EvalSet,
    load_tune_config as load_tune_config,
    SCHEMA as SCHEMA,
    tune_config_from_dict as tune_config_from_dict,
    TuneConfig as TuneConfig,
    TuneConfigError as TuneConfigError,
)
from ._tune_heldout import (
    BASE_VT as BASE_VT,
    candidate_params as candidate_params,
    compare_heldout as compare_heldout,
    heldout_pairs as heldout_pairs,
    HeldoutComparison as HeldoutComparison,
    paired_difference as paired_difference,
    PairedDifference as PairedDifference,
    REFERENCE as REFERENCE,
    reference_params as reference_params,
    refine_best as refine_best,
)
from ._tune_objective import (
    eval_pairs as eval_pairs,
    FAILURE_SCORE as FAILURE_SCORE,
    Objective as Objective,
)
from ._tune_report import (
    render_report as render_report,
    render_top_trials as render_top_trials,
    verdict_text as verdict_text,
    write_outputs as write_outputs,
)
from ._tune_study import (
    _checked_run,
    _finished,
    _STATE,
    check_resume_config as check_resume_config,
    interrupted as interrupted,
    run_study as run_study,
    STUDY_NAME as STUDY_NAME,
    trial_rows as trial_rows,
    TuneWorkerFailure as TuneWorkerFailure,
    worker_seed as worker_seed,
)


def _defaults_note(args: argparse.Namespace, cfg: TuneConfig) -> None:
    """A note naming the study's size when the config leaves sections out (an empty config
    is a whole study on the defaults: hours of work, said before it starts)."""
    given = read_file(args.config, "tune config", TuneConfigError, fmt="toml")
    missing = [name for name in SCHEMA.sections if name not in given]
    if not missing:
        return
    what = ("is empty: every key takes its default" if not given else
            "has no " + ", ".join(f"[{m}]" for m in missing) + ": their keys take their "
            "defaults")
    base = (f"base.preset = '{cfg.base_preset}'" if cfg.base_preset is not None
            else f"base.config = '{cfg.base_config}'")
    note(args, "tune", f"tune config '{args.config}' {what} ({base}; each trial evaluates "
                       f"{cfg.search.n_ic} initial conditions x {cfg.search.n_profiles} "
                       f"profiles over t_final = {cfg.t_final:g} s at dt = {cfg.dt:g} s; the "
                       f"verdict {cfg.heldout_sets} held-out sets of {cfg.heldout.n_ic} x "
                       f"{cfg.heldout.n_profiles}; --trials {args.trials})")


def run_tune(args: argparse.Namespace) -> int:
    """Handler of `pwapv tune CONFIG --trials N --workers W --out FOLDER`."""
    check_run_counts(args.trials, args.workers)
    cfg = _checked_run(args.config, args.trials, args.workers)  # before the folder exists
    _defaults_note(args, cfg)
    t0 = time.perf_counter()
    folder = check_study_folder(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    with hold_output(folder):  # the study and its outputs, one run at a time
        study = run_study(args.config, folder, args.trials, args.workers, verbosity_of(args))
        elapsed = time.perf_counter() - t0
        summary = write_outputs(study, cfg, folder, verbosity=verbosity_of(args))
    done = _finished(study)
    if done < args.trials:
        errors = [t.user_attrs.get("failure") for t in study.get_trials(deepcopy=False)
                  if t.state == _STATE.FAIL and not interrupted(t)]
        print(f"pwapv tune: error: stopped with {done} of {args.trials} trials complete: "
              f"{len(errors)} trials raised an error, the last: {errors[-1] if errors else '?'}",
              file=sys.stderr)
        return EXIT_FAILURE
    print(f"{summary['trials']} trials finished ({summary['failures']} failures) in "
          f"{elapsed:.1f} s")
    print(summary["table"])
    print(summary["verdict"])
    print(f"wrote {args.out}/report.md, trials.csv, history.png, importance.png"
          + (", best_controller.json" if (Path(args.out) / "best_controller.json").exists()
             else ""))
    return 0
