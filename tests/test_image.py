"""What the Docker image runs, run here: the Dockerfile's CMD with its ENV, as an unprivileged
user, from a read-only copy of what its COPY lines put in the image, with the state directory
(its VOLUME) as the one writable place. It must become healthy, and a session created before
a restart must be there after it.

A container is not needed for that (CI has none): the user, the read-only tree and the volume
are what made the image fail before (a relative state file in a root-owned /app). Loopback
only: the CMD's 0.0.0.0 and the image's ports are replaced by 127.0.0.1 and free ports.
"""

from __future__ import annotations

import json
import os
import pwd
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import httpx
import pytest
from conftest import free_port, wait_for

ROOT = Path(__file__).resolve().parent.parent
USER = "nobody"  # a system user with nothing of its own: no home, no writable files


def instructions(path: Path) -> list[tuple[str, str]]:
    """The Dockerfile's (INSTRUCTION, arguments), continuation lines joined, comments out."""
    out, pending = [], ""
    for line in path.read_text().splitlines():
        if not pending and (not line.strip() or line.lstrip().startswith("#")):
            continue
        pending += line.rstrip()
        if pending.endswith("\\"):
            pending = pending[:-1] + " "
            continue
        word, _, rest = pending.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
        pending = ""
    return out


class Image:
    """What the image holds and runs, read from the Dockerfile (the last stage)."""

    def __init__(self, dockerfile: Path):
        self.env: dict[str, str] = {}
        self.copies: list[tuple[str, str]] = []
        self.workdir, self.volumes, self.user = "/", [], "root"
        self.cmd: list[str] = []
        self.healthcheck = ""
        for word, rest in instructions(dockerfile):
            if word == "ENV":
                for pair in shlex.split(rest):
                    key, _, value = pair.partition("=")
                    self.env[key] = value
            elif word == "WORKDIR":
                self.workdir = rest
            elif word == "COPY":
                *sources, dest = shlex.split(rest)
                self.copies += [(s, dest) for s in sources]
            elif word == "VOLUME":
                self.volumes += json.loads(rest) if rest.startswith("[") else rest.split()
            elif word == "USER":
                self.user = rest
            elif word == "CMD":
                self.cmd = json.loads(rest)
            elif word == "HEALTHCHECK":
                self.healthcheck = rest[rest.index("CMD ") + 4:]


IMAGE = Image(ROOT / "Dockerfile")


def test_the_image_runs_as_its_own_user_with_its_state_on_its_volume():
    assert IMAGE.user not in ("root", "0"), "the image must not run its service as root"
    assert IMAGE.volumes == ["/var/lib/evap"]
    vol = IMAGE.volumes[0]
    assert IMAGE.env["EVAP_STATE"] == f"sqlite:///{vol}/state.sqlite"
    assert IMAGE.env["EVAP_JIT_CACHE"].startswith(vol + "/")
    # every package pyproject installs is in the image (the service imports them all)
    find = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = {p.rstrip("*") for p in find["packages"]["find"]["include"]}
    assert packages <= {src for src, _ in IMAGE.copies}, "a package the image does not COPY"


WHOAMI = "import sys; print(sys.version, sys.prefix)"


def unprivileged() -> tuple[list[str], int, int, str]:
    """How to run a command without privilege: as ``USER`` where it can run this interpreter;
    else (an interpreter under root's closed home, as a pyenv build is) as uid 0 with every
    capability dropped, which may write only where the owner's write bit allows, as the
    image's user may. (command prefix, uid, gid, what it is)"""
    who = pwd.getpwnam(USER)
    as_user = ["setpriv", f"--reuid={who.pw_uid}", f"--regid={who.pw_gid}", "--clear-groups",
               "--"]
    mine = subprocess.run([sys.executable, "-c", WHOAMI], capture_output=True, text=True)
    theirs = subprocess.run([*as_user, sys.executable, "-c", WHOAMI], capture_output=True,
                            text=True)
    if theirs.returncode == 0 and theirs.stdout == mine.stdout:
        return as_user, who.pw_uid, who.pw_gid, f"user {USER}"
    return (["setpriv", "--bounding-set=-all", "--inh-caps=-all", "--"], 0, 0,
            f"uid 0 without capabilities ({USER} cannot run {sys.executable})")


@pytest.fixture
def image_tree():
    """A read-only copy of the image's WORKDIR and a volume directory of the service's user."""
    if os.geteuid() != 0:
        pytest.skip("runs the image's command as another user (setpriv): needs root, as CI is")
    if shutil.which("setpriv") is None:
        pytest.skip("setpriv (util-linux) is not installed")
    as_user, uid, gid, what = unprivileged()
    print(f"the image's command runs as {what}")
    base = Path(tempfile.mkdtemp(prefix="evap-image-"))
    base.chmod(0o755)
    app, vol = base / "app", base / "volume"
    app.mkdir()
    for src, dest in IMAGE.copies:
        source, target = ROOT / src, app / dest  # COPY's rules: a folder's contents go
        if source.is_file() and dest.endswith("/"):  # to dest; a file into a dest/ folder
            target = target / source.name
        if source.is_dir():
            shutil.copytree(source, target, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    subprocess.run(["chmod", "-R", "a-w,a+rX", str(app)], check=True)
    vol.mkdir(mode=0o700)
    os.chown(vol, uid, gid)
    try:
        refused = subprocess.run([*as_user, sys.executable, "-c", "open('probe', 'w')"],
                                 cwd=app, capture_output=True)
        assert refused.returncode != 0, "the copy is writable to the service's user"
        yield app, vol, as_user, uid
    finally:
        subprocess.run(["chmod", "-R", "u+w", str(base)], check=False)
        shutil.rmtree(base, ignore_errors=True)


def _image_env(app: Path, vol: Path, zenoh_port: int) -> dict[str, str]:
    """The image's ENV with its paths moved to the copy and the volume, and Zenoh on a free
    loopback port; nothing of this process's environment but a PATH."""
    env = {"PATH": "/usr/bin:/bin", "LANG": "C.UTF-8"}
    for key, value in IMAGE.env.items():
        if key == "PATH":
            continue  # the image's venv; here the interpreter running the tests
        value = value.replace(IMAGE.volumes[0], str(vol)).replace(IMAGE.workdir, str(app))
        env[key] = value
    env["EVAP_ZENOH_LISTEN"] = re.sub(r"tcp/0\.0\.0\.0:\d+", f"tcp/127.0.0.1:{zenoh_port}",
                                      env["EVAP_ZENOH_LISTEN"])
    return env


def _command(port: int) -> list[str]:
    cmd = list(IMAGE.cmd)
    assert cmd[0] == "uvicorn"
    cmd[cmd.index("--host") + 1] = "127.0.0.1"
    cmd[cmd.index("--port") + 1] = str(port)
    return [sys.executable, "-m", *cmd]


def test_the_images_command_serves_and_keeps_its_sessions_across_a_restart(image_tree):
    app, vol, as_user, uid = image_tree
    env = _image_env(app, vol, free_port())
    assert env["EVAP_STATE"] == f"sqlite:///{vol}/state.sqlite"
    # the project's modules come from the copy, not from the tree the tests run in
    find = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = [p.rstrip("*") for p in find["packages"]["find"]["include"]]
    where = subprocess.run(
        [*as_user, sys.executable, "-c",
         f"import importlib; print([importlib.import_module(p).__file__ for p in {packages}])"],
        cwd=app, env=env, capture_output=True, text=True)
    assert where.returncode == 0, where.stderr[-2000:]
    assert all(f.startswith(str(app) + "/") for f in eval(where.stdout)), where.stdout  # noqa: S307

    def start(log: Path):
        port = free_port()
        proc = subprocess.Popen([*as_user, *_command(port)], cwd=app, env=env,
                                stdout=log.open("wb"), stderr=subprocess.STDOUT)
        url = f"http://127.0.0.1:{port}"

        def healthy() -> bool:
            if proc.poll() is not None:
                raise AssertionError(f"the image's command exited ({proc.returncode}):\n"
                                     f"{log.read_text()[-3000:]}")
            try:
                return httpx.get(url + "/healthz", timeout=1.0).status_code == 200
            except httpx.TransportError:
                return False

        wait_for(healthy, 120, "the image's command to answer /healthz")
        check = IMAGE.healthcheck.replace("127.0.0.1:8000", f"127.0.0.1:{port}")
        check = shlex.split(check)
        assert check[0] == "python"
        hc = subprocess.run([*as_user, sys.executable, *check[1:]], cwd=app, env=env,
                            capture_output=True, timeout=30)
        assert hc.returncode == 0, hc.stderr  # the image's HEALTHCHECK passes
        return proc, url

    logs = Path(tempfile.mkdtemp(prefix="evap-image-logs-"))
    proc = None
    try:
        proc, url = start(logs / "first.log")
        r = httpx.post(url + "/sessions", json={"backend": "ekf", "session_id": "img-1"})
        assert r.status_code == 201, r.text
        r = httpx.post(url + "/sessions/img-1/samples", json={"u": [191.7, 215.9], "y": [49.7]})
        assert r.status_code == 200 and r.json()["k"] == 0, r.text
        x_hat = r.json()["x_hat"]
        proc.send_signal(signal.SIGTERM)  # docker stop
        assert proc.wait(60) in (0, -signal.SIGTERM), (logs / "first.log").read_text()[-3000:]
        state = vol / "state.sqlite"
        assert state.is_file() and state.stat().st_uid == uid
        if shutil.which("gcc"):  # the EKF step compiled once, kept for the next process
            assert list((vol / "cache").glob("*.so")), sorted(vol.rglob("*"))
        proc, url = start(logs / "second.log")
        info = httpx.get(url + "/sessions/img-1").json()
        assert info["k"] == 0 and info["estimate"]["x_hat"] == x_hat, info
        assert info["restored"]["clean"] is True, info
    finally:
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
        shutil.rmtree(logs, ignore_errors=True)
