"""armcal tune on a real PostgreSQL server that this module starts in a temporary directory: two
workers share one study and a resumed run adds to it (no trial lost or counted twice), and a
worker killed in mid-trial leaves that trial FAILED, not RUNNING, and its point is tried again."""

from __future__ import annotations

import contextlib
import functools
import glob
import os
import pwd
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from armcal.data.tables import read_measurements, write_measurements
from armcal.errors import ArmcalError
from armcal.experiments.tune import SEARCH_SPACE, _heartbeat_kwargs, tune
from armcal.simulate import simulate

optuna = pytest.importorskip("optuna")

HOW_TO_INSTALL = "run `make test`, or `sh scripts/install-postgresql.sh` and `.venv/bin/pip install -e '.[test]'`"
ROBOT = "staubli_tx2_90l"


def _pg_program(name: str) -> str:
    """``initdb`` / ``pg_ctl``: on PATH, else the newest of Debian's /usr/lib/postgresql/<major>/bin."""
    found = shutil.which(name)
    if found:
        return found
    debian = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"), key=lambda p: int(re.search(r"/(\d+)/bin/", p).group(1)))
    if not debian:
        pytest.fail(f"PostgreSQL's {name} was not found (Debian's postgresql package is missing): {HOW_TO_INSTALL}")
    return debian[-1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _connect(psycopg, port: int, dbname: str):
    """A cursor on ``dbname`` (autocommit); the connection is closed afterwards."""
    with psycopg.connect(host="127.0.0.1", port=port, user="armcal", dbname=dbname, autocommit=True) as con, con.cursor() as cur:
        yield cur


def _run(cmd, what: str, log: Path | None = None) -> None:
    done = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=60)
    if done.returncode != 0:
        said = done.stderr.strip() or done.stdout.strip()
        if log is not None and log.is_file():
            said += " | server log: " + " / ".join(log.read_text(errors="replace").strip().splitlines()[-5:])
        pytest.fail(f"{what} failed ({done.returncode}): {said}")


@pytest.fixture(scope="module")
def server():
    """A PostgreSQL cluster of its own (initdb into a temporary directory, loopback only, a free
    port, its socket in that directory), stopped and removed at the end. Yields
    ``(connect, url)``: ``with connect() as cursor`` on the database ``tune``, and its storage URL."""
    try:
        import psycopg
    except ImportError:
        pytest.fail(f"the PostgreSQL driver psycopg (3) is not installed: {HOW_TO_INSTALL}")
    initdb, pg_ctl = _pg_program("initdb"), _pg_program("pg_ctl")
    root = Path(tempfile.mkdtemp(prefix="armcal-pg-"))
    as_owner = []
    if os.geteuid() == 0:  # initdb refuses to run as root: the cluster belongs to the package's postgres user
        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            pytest.fail(f"running as root and there is no postgres system user to own the test cluster: {HOW_TO_INSTALL}")
        os.chown(root, pw.pw_uid, pw.pw_gid)
        as_owner = ["runuser", "-u", "postgres", "--"]
    data, port = root / "data", _free_port()
    options = f"-c listen_addresses=127.0.0.1 -p {port} -k {root} -c fsync=off -c max_connections=50"
    try:
        _run([*as_owner, initdb, "-D", data, "-U", "armcal", "--auth=trust", "-E", "UTF8", "--no-sync"], "initdb")
        _run([*as_owner, pg_ctl, "-D", data, "-l", root / "server.log", "-o", options, "-w", "-t", "30", "start"], "pg_ctl start", root / "server.log")
        with _connect(psycopg, port, "postgres") as cur:
            cur.execute("CREATE DATABASE tune")
        connect = functools.partial(_connect, psycopg, port, "tune")

        yield connect, f"postgresql+psycopg://armcal@127.0.0.1:{port}/tune"
    finally:
        subprocess.run([*as_owner, pg_ctl, "-D", str(data), "-m", "immediate", "-w", "stop"], capture_output=True, timeout=60)
        shutil.rmtree(root, ignore_errors=True)


def test_heartbeat_on_database_files_and_servers_not_on_in_memory_sqlite():
    for url in ("sqlite:////tmp/study.db", "postgresql+psycopg://armcal@db/tune"):
        kwargs = _heartbeat_kwargs(url, 60)  # interval, grace period and the retry callback (its name depends on optuna's version)
        assert len(kwargs) == 3 and (kwargs["heartbeat_interval"], kwargs["grace_period"]) == (60, 120)
    for url in ("sqlite://", "sqlite:///:memory:"):  # a heartbeat thread would open a database of its own
        assert _heartbeat_kwargs(url, 60) == {}
    assert _heartbeat_kwargs("sqlite:////tmp/study.db", None) == {}
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ArmcalError, match="heartbeat_s"):
            _heartbeat_kwargs("sqlite:////tmp/study.db", bad)


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    meas, _ = simulate(ROBOT, "realistic", 100, seed=5)
    path = tmp_path_factory.mktemp("tune-pg") / "data.csv"
    write_measurements(meas, path)
    return path


def _worker(data_file, url, study, worker, trials, out):
    cmd = [sys.executable, "-m", "armcal", "tune", str(data_file), "--robot", ROBOT, "--trials", str(trials), "--storage", url, "--study", study, "--out", str(out), "--worker", str(worker), "--max-epochs", "2", "--seed", "4"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ, PYTHONWARNINGS="ignore"), text=True)


def _states(connect, study) -> dict[str, int]:
    """Trials of ``study`` per state, read from optuna's tables with SQL (not through optuna)."""
    with connect() as cur:
        cur.execute("SELECT t.state, count(*) FROM trials t JOIN studies s USING (study_id) WHERE s.study_name = %s GROUP BY t.state", (study,))
        return {str(state): int(n) for state, n in cur.fetchall()}


def test_two_workers_share_a_study_then_one_resumes(server, data_file, tmp_path):
    connect, url = server
    procs = [_worker(data_file, url, "shared", w, 2, tmp_path / f"out{w}") for w in (0, 1)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err
    assert _states(connect, "shared") == {"COMPLETE": 4}

    res = tune(read_measurements(data_file), ROBOT, trials=1, storage=url, study_name="shared", out_dir=tmp_path / "resumed", seed=4, worker=0, max_epochs=2)
    assert res.n_trials == 5 and res.n_added == 1
    assert _states(connect, "shared") == {"COMPLETE": 5}
    trials = optuna.load_study(study_name="shared", storage=url).trials
    assert sorted(t.number for t in trials) == [0, 1, 2, 3, 4]  # none lost, none counted twice
    assert sorted(t.user_attrs["worker"] for t in trials) == [0, 0, 0, 1, 1]
    assert len({tuple(sorted(t.params.items())) for t in trials}) == 5  # every sampler drew its own points


def _first_trial_fitting(connect, study) -> bool:
    """Whether trial 0 of ``study`` is RUNNING, has beaten once and has drawn all its parameters:
    it is fitting, for seconds (its LM fits choose the joint-error model the later trials reuse)."""
    with connect() as cur:
        cur.execute(
            "SELECT t.number FROM trials t JOIN studies s USING (study_id) JOIN trial_heartbeats h USING (trial_id)"
            " WHERE s.study_name = %s AND t.number = 0 AND t.state = 'RUNNING' AND (SELECT count(*) FROM trial_params p WHERE p.trial_id = t.trial_id) = %s",
            (study, len(SEARCH_SPACE)),
        )
        return cur.fetchone() is not None


def test_a_worker_killed_in_mid_trial_leaves_it_failed_and_the_next_run_goes_on(server, data_file, tmp_path):
    connect, url = server
    proc = _worker(data_file, url, "killed", 0, 3, tmp_path / "out0")
    try:
        deadline = time.monotonic() + 120
        while not _first_trial_fitting(connect, "killed"):
            if proc.poll() is not None:
                pytest.fail(f"the worker ended before a trial could be caught running: {proc.communicate()[1]}")
            if time.monotonic() > deadline:
                pytest.fail("the worker's first trial was not seen fitting (running, with a heartbeat) within 120 s")
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=60)
    killed = 0
    assert _states(connect, "killed") == {"RUNNING": 1}  # and nothing else would ever finish it
    time.sleep(2.5)  # past the resumed run's grace period (2 heartbeats of 1 s)

    res = tune(read_measurements(data_file), ROBOT, trials=1, storage=url, study_name="killed", out_dir=tmp_path / "resumed", seed=4, worker=1, max_epochs=2, heartbeat_s=1)
    after = _states(connect, "killed")
    assert after == {"FAIL": 1, "COMPLETE": 1}
    assert res.n_trials == after["COMPLETE"]
    trials = {t.number: t for t in optuna.load_study(study_name="killed", storage=url).trials}
    assert trials[killed].state == optuna.trial.TrialState.FAIL
    retry = max(trials.values(), key=lambda t: t.number)
    assert retry.state == optuna.trial.TrialState.COMPLETE and retry.user_attrs["worker"] == 1
    assert retry.system_attrs["failed_trial"] == killed and retry.params == trials[killed].params  # the killed point is tried again
