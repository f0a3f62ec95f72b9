"""Hyper-parameter search of the hybrid calibrator (section 4.4, Tables 6 and 7, Fig. 12).

Optuna's TPE sampler searches the space of Table 6 (:data:`SEARCH_SPACE`, mapped onto
:class:`~armcal.training.TrainConfig` keys). A trial trains a ``hybrid`` calibrator (LM prior)
on the training part of a seeded 70 / 15 / 15 split, stopping early on the validation part, and
scores it on that validation part with eq. 18 (:func:`tuning_objective`)::

    E = 1/N_v Σ_i ( ‖P_pred,i − P_i‖₁ + 0.1 · arccos((tr(R_pred,i · R_iᵀ) − 1) / 2) )

(mm and rad; ‖·‖₁ the sum of the absolute coordinate errors). The best trial is trained again
and re-scored on the held-out test part.

The study lives in an Optuna storage (a database URL; SQLite ``sqlite:///OUT/study.db`` by
default) and is opened with ``load_if_exists=True``: a run resumes an existing study, and several
processes started on one storage and study name share it (give each its own ``worker`` so their
samplers draw different points), on one machine (SQLite) or on several (a PostgreSQL server,
``postgresql://user@host/db``, with ``pip install 'armcal[postgres]'``). On a database file or
server the running trials write a heartbeat: a trial whose worker died is marked FAILED by the
next trial started on the study and its point is tried again. A study remembers the data, split
seed and settings it was created with and refuses a run on anything else.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from armcal.errors import ArmcalError
from armcal.data.measurements import Measurements

__all__ = ["SEARCH_SPACE", "ORIENTATION_WEIGHT", "HEARTBEAT_S", "suggest_params", "tuning_objective", "default_storage", "data_fingerprint", "open_study", "TuneResult", "tune", "trials_frame"]

SEARCH_SPACE: dict[str, tuple[str, float, float]] = {
    "batch_size": ("int", 16, 64),
    "lr_pos": ("log", 1e-5, 1e-3),
    "lr_rot": ("log", 1e-5, 1e-3),
    "weight_decay_pos": ("log", 1e-6, 1e-3),
    "weight_decay_rot": ("log", 1e-6, 1e-3),
    "dropout_pos": ("float", 0.0, 0.5),
    "dropout_rot": ("float", 0.0, 0.5),
}
"""Table 6: ``TrainConfig`` key → (kind, low, high); ``int`` and ``float`` uniform, ``log`` log-uniform."""

ORIENTATION_WEIGHT = 0.1
"""Weight of the rotation angle (rad) against the L1 position error (mm) in eq. 18."""


def suggest_params(trial) -> dict:
    """One point of :data:`SEARCH_SPACE` drawn by an Optuna trial (TrainConfig keys)."""
    out = {}
    for name, (kind, lo, hi) in SEARCH_SPACE.items():
        if kind == "int":
            out[name] = trial.suggest_int(name, int(lo), int(hi))
        else:
            out[name] = trial.suggest_float(name, lo, hi, log=(kind == "log"))
    return out


def tuning_objective(P_pred, R_pred, P, R, weight: float = ORIENTATION_WEIGHT) -> float:
    """Eq. 18: mean over poses of ``‖P_pred − P‖₁`` (mm) ``+ weight · angle(R_pred · Rᵀ)`` (rad).

    Args:
        P_pred, P: (N, 3) positions, mm.
        R_pred, R: (N, 3, 3) rotations, or None (position-only: the angle term is dropped).
    The cosine is clamped to [-1, 1] before the arccos.
    """
    P_pred = np.asarray(P_pred, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    if P_pred.shape != P.shape or P.ndim != 2 or P.shape[1] != 3 or len(P) == 0:
        raise ArmcalError(f"tuning_objective: expected two (N, 3) position arrays with N >= 1, found {P_pred.shape} and {P.shape}")
    e = np.abs(P_pred - P).sum(-1)
    if R is not None and R_pred is not None:
        tr = np.einsum("nij,nij->n", np.asarray(R_pred, dtype=np.float64), np.asarray(R, dtype=np.float64))  # tr(R_pred · Rᵀ)
        e = e + weight * np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))
    return float(e.mean())


def default_storage(out_dir) -> str:
    """``sqlite:///OUT/study.db`` (absolute path)."""
    return f"sqlite:///{(Path(out_dir).resolve() / 'study.db').as_posix()}"


def data_fingerprint(data: Measurements) -> str:
    """SHA-256 (first 16 hex digits) of the joints, positions and rotations of a campaign."""
    h = hashlib.sha256()
    for a in (data.q, data.position, data.rotation):
        if a is not None:
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    h.update("|".join(map(str, data.session.tolist() + data.target.tolist())).encode())
    return h.hexdigest()[:16]


HEARTBEAT_S = 60
"""Seconds between the heartbeats a running trial writes to its database. A trial silent for twice
as long (its worker killed, its machine gone) is marked FAILED by the next trial any worker starts
on the study, and its point is queued to be tried once more."""


def _in_memory_sqlite(url: str) -> bool:
    """True for ``sqlite://`` and ``sqlite:///:memory:``: one database per connection, so a
    heartbeat thread (its own connection) would write to a database nobody else sees."""
    from sqlalchemy.engine import make_url

    try:
        u = make_url(url)
    except Exception:  # a bad URL is reported by _storage
        return False
    return u.get_backend_name() == "sqlite" and (u.database in (None, "", ":memory:") or u.query.get("mode") == "memory")


def _heartbeat_kwargs(url: str, heartbeat_s: int | None) -> dict:
    """``RDBStorage`` arguments that make running trials beat every ``heartbeat_s`` s and fail and
    retry (once) the stale ones; none for an in-memory SQLite database or ``heartbeat_s=None``."""
    import inspect
    import warnings

    import optuna

    if heartbeat_s is None or _in_memory_sqlite(url):
        return {}
    if isinstance(heartbeat_s, bool) or not isinstance(heartbeat_s, int) or heartbeat_s < 1:
        raise ArmcalError(f"heartbeat_s must be a positive integer (seconds) or None, found {heartbeat_s!r}")
    storages = optuna.storages
    retry = getattr(storages, "RetryHeartbeatStaleTrialCallback", None) or storages.RetryFailedTrialCallback  # renamed in optuna 4.9
    name = "heartbeat_stale_trial_callback" if "heartbeat_stale_trial_callback" in inspect.signature(storages.RDBStorage).parameters else "failed_trial_callback"
    with warnings.catch_warnings():  # optuna calls the heartbeat and the retry "experimental"
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        callback = retry(max_retry=1)
    return {"heartbeat_interval": heartbeat_s, "grace_period": 2 * heartbeat_s, name: callback}


def _storage(url: str, heartbeat_s: int | None = HEARTBEAT_S):
    import warnings

    import optuna
    import sqlalchemy.exc

    kwargs = {"connect_args": {"timeout": 120}} if url.startswith("sqlite") else {}
    beat = _heartbeat_kwargs(url, heartbeat_s)
    last = None
    for attempt in range(8):  # processes starting together on a fresh database race to create its tables
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                return optuna.storages.RDBStorage(url, engine_kwargs=kwargs, **beat)
        except (sqlalchemy.exc.OperationalError, sqlalchemy.exc.IntegrityError) as exc:
            last = exc
            time.sleep(0.2 * (attempt + 1))
        except sqlalchemy.exc.ProgrammingError as exc:  # PostgreSQL: "relation alembic_version already exists", made by the other process
            if "already exists" not in str(exc):
                raise ArmcalError(f"--storage {url}: the database refused optuna's tables ({str(exc).splitlines()[0]}); use an empty database or one optuna made") from None
            last = exc
            time.sleep(0.2 * (attempt + 1))
        except ImportError as exc:  # optuna re-raises a missing driver as a plain ImportError
            raise ArmcalError(f"--storage {url}: no database driver for it ({exc.__cause__ or exc}); for PostgreSQL: pip install 'armcal[postgres]'") from None
        except (sqlalchemy.exc.ArgumentError, ValueError) as exc:
            raise ArmcalError(f"--storage {url}: not a usable database URL ({exc}); use e.g. sqlite:///study.db") from None
    raise ArmcalError(f"--storage {url}: cannot open the database ({str(last).splitlines()[0] if last else ''}); check the URL, the server and the permissions")


def open_study(storage: str, study_name: str, *, seed: int, worker: int, settings: dict, heartbeat_s: int | None = HEARTBEAT_S):
    """Create or load the study ``study_name`` on ``storage`` (TPE sampler, minimise).

    ``settings`` (data fingerprint, split seed, preset …) is stored with a new study; loading a
    study created with other settings raises :class:`ArmcalError`. The sampler is seeded from
    ``seed``, ``worker`` and the number of trials the study already has. On a database its
    trials beat every ``heartbeat_s`` seconds (see :data:`HEARTBEAT_S`; None: no heartbeat).
    """
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    st = _storage(storage, heartbeat_s)
    probe = optuna.create_study(storage=st, study_name=study_name, direction="minimize", load_if_exists=True)
    known = probe.user_attrs.get("armcal")
    if known is None:
        probe.set_user_attr("armcal", settings)
    elif known != settings:
        diff = sorted(k for k in set(known) | set(settings) if known.get(k) != settings.get(k))
        raise ArmcalError(f"study {study_name!r} on {storage} was created with other {', '.join(diff)}; resume it with the same data and options, or choose another --study")
    if probe.direction != optuna.study.StudyDirection.MINIMIZE:
        raise ArmcalError(f"study {study_name!r} maximises; armcal's tuning studies minimise eq. 18: choose another --study")
    state = np.random.SeedSequence([int(seed), int(worker), len(probe.trials)]).generate_state(1)[0]
    sampler = optuna.samplers.TPESampler(seed=int(state))
    return optuna.load_study(storage=st, study_name=study_name, sampler=sampler)


def trials_frame(study):
    """One row per trial: ``number, state, value, <search keys>, duration_s`` and the trial's
    validation metrics (``val_position_rmse_mm``, ``val_orientation_rmse_deg``)."""
    import pandas as pd

    rows = []
    for t in study.get_trials(deepcopy=False):
        row = {"number": t.number, "state": t.state.name, "value": t.value if t.value is not None else float("nan")}
        row.update({k: t.params.get(k, float("nan")) for k in SEARCH_SPACE})
        dur = t.duration
        row["duration_s"] = dur.total_seconds() if dur is not None else float("nan")
        for k in ("val_position_rmse_mm", "val_orientation_rmse_deg", "worker"):
            row[k] = t.user_attrs.get(k, float("nan"))
        rows.append(row)
    cols = ["number", "state", "value", *SEARCH_SPACE, "duration_s", "val_position_rmse_mm", "val_orientation_rmse_deg", "worker"]
    return pd.DataFrame(rows, columns=cols)


@dataclass
class TuneResult:
    study_name: str
    storage: str
    best_params: dict
    best_value: float
    best_trial: int
    test: dict
    n_trials: int
    n_added: int
    paths: list

    def summary(self) -> str:
        p, o = self.test["position_mm"], self.test.get("orientation_deg")
        tuned = ", ".join(f"{k}={self.best_params[k]:.3g}" for k in SEARCH_SPACE)
        lines = [
            f"study {self.study_name}: {self.n_trials} finished trials ({self.n_added} added by this run); best trial {self.best_trial}, validation objective (eq. 18) {self.best_value:.4f}",
            f"best: {tuned}",
            f"test: objective {self.test['objective']:.4f}, position rmse {p['rmse']:.4f} mm" + (f", orientation rmse {o['rmse']:.4f} deg" if o else ""),
            f"wrote {', '.join(str(x) for x in self.paths)}",
        ]
        return "\n".join(lines)


def _config(preset: str | None, params: dict, max_epochs: int | None, seed: int):
    from armcal.learning.training import TrainConfig, resolve_config

    cfg = resolve_config(preset, params)
    over = {"seed": int(seed)}
    if max_epochs is not None:
        over["max_epochs"] = int(max_epochs)
    return TrainConfig.from_dict(over, base=cfg)


class _Fitter:
    """Fits the trials' hybrid calibrators; every trial has the same skeleton, so the joint-error
    model the first fit chose on validation is passed to the later ones (one LM fit each, not three)."""

    def __init__(self, robot, fit_data: Measurements, val_fraction: float, seed: int):
        self.robot, self.fit_data, self.val_fraction, self.seed = robot, fit_data, val_fraction, seed
        self.identification = None

    def __call__(self, cfg):
        from armcal.calibrator import Calibrator

        params = {k: v for k, v in cfg.to_dict().items() if k != "num_threads"}
        cal = Calibrator(self.robot, method="hybrid", prior="lm", params=params, identification=self.identification, seed=self.seed, val_fraction=self.val_fraction, keep_better=False)
        cal.fit(self.fit_data)
        choice = getattr(cal, "joint_error_choice_", None)
        if self.identification is None and isinstance(choice, dict) and "chosen" in choice:
            self.identification = {"joint_errors": choice["chosen"]}
        return cal


def _score(cal, part: Measurements) -> tuple[float, dict]:
    P, R = cal.predict(part.q, part.session, part.target)
    R = R if part.has_orientation else None
    return tuning_objective(P, R, part.position, part.rotation), cal.score(part)


def tune(
    data: Measurements,
    robot,
    *,
    trials: int,
    study_name: str,
    out_dir,
    storage: str | None = None,
    seed: int = 0,
    worker: int = 0,
    preset: str | None = "paper",
    max_epochs: int | None = None,
    progress: bool = False,
    heartbeat_s: int | None = HEARTBEAT_S,
) -> TuneResult:
    """Add ``trials`` trials to the study, then write ``best.json``, ``trials.csv`` and Fig. 12.

    Args:
        data: the campaign; split 70 / 15 / 15 with ``seed``.
        robot: nominal robot.
        trials: trials this call adds.
        study_name, storage: the Optuna study and its database URL (default :func:`default_storage`).
        out_dir: output directory.
        seed: seeds the split, the networks (every trial the same) and the sampler.
        worker: number of this process among those sharing the study (seeds its sampler).
        preset: settings outside the search space (``"paper"``: Adam, constant learning rate).
        max_epochs: cap on epochs per stage (quick runs).
        progress: Optuna's progress bar on stderr.
        heartbeat_s: seconds between a running trial's heartbeats; a trial silent for twice as
            long (its worker killed) is marked FAILED and its point retried once (:data:`HEARTBEAT_S`).
    Returns:
        a :class:`TuneResult`; ``best.json`` holds ``{"params": {TrainConfig keys}, "value",
        "trial", "test": {error report + "objective"}, ...}`` and is accepted by
        ``armcal calibrate --params``.
    """
    from armcal.data.splits import calibration_split, experiment_split
    from armcal.model.robot import load_robot

    _check_trials_and_preset(trials, preset)
    robot = load_robot(robot)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    storage = storage or default_storage(out)
    train, val, test = experiment_split(data, None, seed)
    fit_data, val_fraction = calibration_split(train, val, seed)
    _config(preset, {}, max_epochs, seed)  # reject bad settings before touching the study
    settings = {"data": data_fingerprint(data), "n": int(data.n), "seed": int(seed), "robot": robot.name, "preset": preset, "max_epochs": max_epochs}
    study = open_study(storage, study_name, seed=seed, worker=worker, settings=settings, heartbeat_s=heartbeat_s)
    fit = _Fitter(robot, fit_data, val_fraction, seed)

    def objective(trial):
        cfg = _config(preset, suggest_params(trial), max_epochs, seed)
        value, rep = _score(fit(cfg), val)
        trial.set_user_attr("val_position_rmse_mm", rep["position_mm"]["rmse"])
        if rep["orientation_deg"]:
            trial.set_user_attr("val_orientation_rmse_deg", rep["orientation_deg"]["rmse"])
        trial.set_user_attr("worker", int(worker))
        return value

    study.optimize(objective, n_trials=trials, show_progress_bar=progress, gc_after_trial=False)
    done = _finished_trials(study, study_name, storage)
    best = min(done, key=lambda t: t.value)
    cfg = _config(preset, {k: best.params[k] for k in SEARCH_SPACE}, max_epochs, seed)
    test_value, test_rep = _score(fit(cfg), test)
    params = {k: v for k, v in cfg.to_dict().items() if k not in ("seed", "num_threads")}
    doc = {
        "params": params,
        "value": float(best.value),
        "trial": int(best.number),
        "test": {**test_rep, "objective": test_value},
        "objective": "eq. 18: mean of L1 position error (mm) + 0.1 * rotation angle (rad), validation part",
        "study": study_name,
        "storage": storage,
        "n_trials": len(done),
        "split": {"train": train.n, "val": val.n, "test": test.n, "seed": int(seed)},
        "preset": preset,
    }
    paths = _write_tune_outputs(doc, study, out)
    return TuneResult(study_name, storage, params, float(best.value), int(best.number), doc["test"], len(done), trials, paths)


def _check_trials_and_preset(trials, preset: str | None) -> None:
    from armcal.learning.training import PRESETS

    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise ArmcalError(f"trials must be a positive integer, found {trials!r}")
    if preset is not None and preset not in PRESETS:
        raise ArmcalError(f"unknown training preset {preset!r}; choose one of {', '.join(PRESETS)}")


def _finished_trials(study, study_name: str, storage: str) -> list:
    """The study's complete trials (of every worker); raises when there is none."""
    import optuna

    done = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        raise ArmcalError(f"study {study_name!r} has no finished trial; see the failed trials in {storage}")
    return done


def _write_tune_outputs(doc: dict, study, out: Path) -> list[Path]:
    """``best.json``, ``trials.csv`` and Fig. 12 (``lr_objective.png``) in ``out``; returns their paths."""
    from armcal._io import atomic_path
    from armcal.data.tables import write_table
    from armcal.experiments import figures

    paths = [out / "best.json", out / "trials.csv"]
    with atomic_path(out / "best.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=1))
    df = trials_frame(study)
    write_table(df, out / "trials.csv")
    ok = df[df["state"] == "COMPLETE"]
    paths.append(Path(figures.lr_objective_plot(ok[["number", "lr_pos", "lr_rot", "value"]].reset_index(drop=True), out / "lr_objective.png")))
    return paths
