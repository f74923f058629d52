"""``python -m clients.opcua_plant``: simulated plants of a class, served over OPC UA.

    python -m clients.opcua_plant --plants 3 --inputs prbs,steps,operating --port 4840 \\
        --write-map bridge.toml
    python -m clients.opcua_plant --plant quadruple_tank --plants 2 --write-map qt.toml

Each plant is an instance of the class (``--plant``: a built-in name or a plant-class file,
default the evaporator) drawn and simulated by the project's simulator
(:mod:`training.simulate`: parameters, initial state, inputs of a kind of SPEC 1.4, process and
measurement noise), continued chunk after chunk so that it runs for as long as the server does.
Plant ``i`` (from 1) has, in the namespace ``urn:evap-metafilter:plants``, nodes named after
the class's variables (the evaporator's in brackets):

- ``Plant<i>.<input>`` (``P100``, ``F200``) and ``Plant<i>.<output>`` (``P2``, the
  measurement y), written at every sample with the sample's time as their source timestamp;
- ``Plant<i>.<state>_true`` (``X2_true``, ``P2_true``): the true state, to compare with;
- writable nodes for the bridge: ``<state>_hat``, ``<state>_std`` (``X2_hat``, ``P2_hat``,
  ``X2_std``, ``P2_std``; Double), ``in_support`` (Boolean), ``k`` (Int64), ``status``
  (String), ``gaps`` (Int64).

The clock is real time (a sample every ``--period`` seconds) or ``manual``: the plants step
only when :meth:`PlantServer.advance` is called (tests) or the ``Plants.Advance(n)`` method is
called over OPC UA. ``--f200-unit t/h`` (the evaporator only) reports F200 as a plant might,
so that the map's ``scale`` has something to do. The server keeps the estimates the bridge
writes (per plant, by the sample they belong to) and, in real time, logs their RMSE against
the true state, per state.

Security: ``--certificate``/``--private-key`` serve only Basic256Sha256 endpoints; client
certificates are trusted when they are in ``--trust``; a refused one is saved under
``rejected/`` beside it, and the log says which file to move to trust it. ``--user`` with
``--password-env`` or ``--password-file`` requires that user (compared in constant time).

Imports the training simulator, plants.registry (the classes) and asyncua.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import hashlib
import hmac
import json
import logging
import math
import os
import sys
import time
from collections import deque
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch
from asyncua import Server, ua
from asyncua.common.callback import CallbackType
from asyncua.crypto.permission_rules import User, UserRole
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions
from asyncua.server.user_managers import UserManager

from clients.opcua.certs import der, describe, thumbprint
from plants import registry
from plants.declaration import PlantClass, PlantClassError
from training.simulate import (
    INPUT_KINDS,
    class_prior,
    outputs,
    resolved,
    sample_inputs,
    sample_instances,
    simulate,
)

log = logging.getLogger("evap.opcua.plant_server")

NAMESPACE = "urn:evap-metafilter:plants"
APPLICATION_URI = "urn:evap-metafilter:opcua-plant"
F200_UNITS = {"kg/min": 1.0, "t/h": 60.0 / 1000.0}  # plant value = class value * factor
KEEP = 3600  # samples and writes remembered per plant (an hour at 1 s), by default
BRIDGE_NODES = {"in_support": ua.VariantType.Boolean, "k": ua.VariantType.Int64,
                "status": ua.VariantType.String, "gaps": ua.VariantType.Int64}


def read_nodes(pc: PlantClass) -> tuple[str, ...]:
    """What a plant of class ``pc`` serves: its inputs, its outputs, its true state
    (the evaporator: P100, F200, P2, X2_true, P2_true)."""
    return (*pc.input_names, *pc.output_names, *(f"{x}_true" for x in pc.state_names))


def write_nodes(pc: PlantClass) -> dict[str, ua.VariantType]:
    """The nodes the bridge writes: per state ``<state>_hat`` and ``<state>_std``, then
    in_support, k, status, gaps (the evaporator: X2_hat, P2_hat, X2_std, P2_std, ...)."""
    per_state = {f"{x}{end}": ua.VariantType.Double
                 for end in ("_hat", "_std") for x in pc.state_names}
    return {**per_state, **BRIDGE_NODES}


def check_node_names(pc: PlantClass) -> None:
    """A class whose variables' node names collide (an output named like an input, or like
    ``<state>_hat``) cannot be served: say which."""
    names = [*read_nodes(pc), *write_nodes(pc)]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"plant class {pc.name!r}: node name(s) {', '.join(dup)} would be used "
                         "twice (inputs, outputs, <state>_true, <state>_hat, <state>_std and "
                         "in_support, k, status, gaps are one folder): rename the variables")


class SimulatedPlants:
    """``n`` instances of the class ``plant``, all of one input kind, stepped one sample at a
    time.

    The first ``chunk`` samples are :func:`training.simulate.sample_instances` (an accepted
    instance: its trajectory stays in the physical range); each next chunk continues the
    trajectory with new inputs of the same kind and new noise, through the same
    :func:`training.simulate.simulate` and :func:`training.simulate.outputs`.
    """

    def __init__(self, n: int, inputs: str = "prbs", seed: int = 0, chunk: int = 500,
                 plant: str | PlantClass = registry.DEFAULT):
        if inputs not in INPUT_KINDS:
            raise ValueError(f"unknown input kind {inputs!r}: one of {', '.join(INPUT_KINDS)}")
        self.n, self.chunk = n, chunk
        self.gen = torch.Generator().manual_seed(seed)
        self.prior = class_prior(plant, inputs=inputs)
        self.cls = self.prior.cls
        first = sample_instances(n, chunk, self.gen, self.prior)
        self.params = first["params"]  # (n, n_params)
        self._u, self._x, self._y = first["u"], first["x"], first["y"]
        self._i = 0  # index in the chunk

    def step(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The current sample: ``u`` (n, nu), ``y`` (n, ny), true ``x`` (n, nx); then
        advance."""
        if self._i == self.chunk:
            self._next_chunk()
        i = self._i
        self._i += 1
        return self._u[:, i].numpy(), self._y[:, i].numpy(), self._x[:, i].numpy()

    def _next_chunk(self) -> None:
        r, pc = resolved(self.prior), self.cls
        q_std = r["q"].sqrt()
        n, T = self.n, self.chunk
        # x0 of the next chunk: one more step of the last sample (its input held, its noise).
        u_last = self._u[:, -1:].expand(n, 2, pc.nu)
        w_last = torch.randn(n, 2, pc.nx, generator=self.gen, dtype=torch.float64) * q_std
        x0 = simulate(self.params, self._x[:, -1], u_last, w_last, r["Ts"], pc)[:, 1]
        u = sample_inputs(n, T, self.gen, self.prior)
        w = torch.randn(n, T, pc.nx, generator=self.gen, dtype=torch.float64) * q_std
        v = torch.randn(n, T, pc.ny, generator=self.gen, dtype=torch.float64) * r["r"].sqrt()
        x = simulate(self.params, x0, u, w, r["Ts"], pc)
        self._u, self._x, self._y, self._i = u, x, outputs(self.params, x, u, pc) + v, 0


class PlantServer:
    """An asyncua server of ``n`` simulated plants (``inputs``: a kind per plant, cycled)."""

    def __init__(self, n: int = 1, port: int = 4840, host: str = "127.0.0.1",
                 inputs: tuple[str, ...] = ("prbs",), seed: int = 0, f200_unit: str = "kg/min",
                 certificate: Path | None = None, private_key: Path | None = None,
                 trust: Path | None = None, user: str | None = None,
                 password: str | None = None, application_uri: str = APPLICATION_URI,
                 keep: int = KEEP, plant: str | PlantClass = registry.DEFAULT):
        self.n, self.url = n, f"opc.tcp://{host}:{port}/"
        self.cls = registry.load(plant)
        check_node_names(self.cls)
        self.read_nodes, self.write_nodes = read_nodes(self.cls), write_nodes(self.cls)
        self.unit_factors = _unit_factors(self.cls, f200_unit)  # input name -> served / class
        kinds = [inputs[i % len(inputs)] for i in range(n)]
        self.groups = {kind: SimulatedPlants(kinds.count(kind), kind, seed + j, plant=self.cls)
                       for j, kind in enumerate(dict.fromkeys(kinds))}
        # plant i -> (its group, its row in the group)
        rows: dict[str, int] = {}
        self.where = []
        for kind in kinds:
            self.where.append((kind, rows.get(kind, 0)))
            rows[kind] = rows.get(kind, 0) + 1
        self.kinds = kinds
        self.security = (certificate, private_key, trust)
        self.user = user
        self._password_digest = hashlib.sha256(password.encode()).digest() if password else None
        self.application_uri = application_uri
        self.k = -1  # the last sample written
        # What each plant served (time, u, y, x), by time in 0.1 ms, and what the bridge
        # wrote to it: the last ``keep`` of each, for the RMSE report and for tests.
        self.keep = keep
        self.steps: list[dict[int, tuple]] = [{} for _ in range(n)]
        self.writes: list[deque] = [deque(maxlen=keep) for _ in range(n)]
        self.status: dict[tuple[int, str], ua.StatusCode] = {}
        self.rejected: list[Path] = []
        self._last_time = 0.0
        self.server: Server | None = None
        self.ns = 2

    # --- nodes ------------------------------------------------------------------------------

    def node_id(self, i: int, name: str) -> str:
        """``ns=<ns>;s=Plant<i+1>.<name>`` (plants are numbered from 1 on the wire)."""
        return f"ns={self.ns};s=Plant{i + 1}.{name}"

    async def start(self) -> None:
        cert, key, trust = self.security
        server = Server(user_manager=_OneUser(self.user, self._password_digest)
                        if self.user else None)
        await server.init()
        server.set_endpoint(self.url)
        server.set_server_name("evap-metafilter simulated plants")
        await server.set_application_uri(self.application_uri)
        if cert is not None:
            await server.load_certificate(str(cert))
            await server.load_private_key(str(key))
            server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
                                        ua.SecurityPolicyType.Basic256Sha256_Sign])
            if trust is not None:
                server.set_certificate_validator(_TrustDirValidator(trust, self.rejected))
        else:
            server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        server.set_identity_tokens([ua.UserNameIdentityToken] if self.user
                                   else [ua.AnonymousIdentityToken])
        self.ns = await server.register_namespace(NAMESPACE)
        folder = await server.nodes.objects.add_folder(ua.NodeId("Plants", self.ns), "Plants")
        await folder.add_method(ua.NodeId("Plants.Advance", self.ns), "Advance",
                                self._advance_method, [ua.VariantType.UInt32],
                                [ua.VariantType.Int64])
        for i in range(self.n):
            obj = await folder.add_object(ua.NodeId(f"Plant{i + 1}", self.ns), f"Plant{i + 1}")
            for name in self.read_nodes:
                v = await obj.add_variable(ua.NodeId(f"Plant{i + 1}.{name}", self.ns), name,
                                           ua.Variant(), datatype=ua.NodeId(ua.ObjectIds.Double))
                await v.write_value(ua.DataValue(StatusCode=ua.StatusCode(
                    ua.StatusCodes.BadWaitingForInitialData)))  # no sample yet
            for name, vt in self.write_nodes.items():
                v = await obj.add_variable(ua.NodeId(f"Plant{i + 1}.{name}", self.ns), name,
                                           ua.Variant(), datatype=ua.NodeId(vt.value))
                await v.set_writable()
        server.subscribe_server_callback(CallbackType.PostWrite, self._on_write)
        await server.start()
        self.server = server
        log.info("serving %d plant(s) on %s (%s)", self.n, self.url,
                 "Basic256Sha256" if cert else "no security")

    async def stop(self) -> None:
        if self.server is not None:
            await self.server.stop()
            self.server = None

    # --- the clock --------------------------------------------------------------------------

    async def advance(self, steps: int = 1) -> int:
        """Step every plant ``steps`` samples and write each; returns the last sample's k."""
        for _ in range(steps):
            await self._write_sample()
        return self.k

    async def _advance_method(self, parent, steps) -> list[ua.Variant]:
        n = steps.Value if isinstance(steps, ua.Variant) else int(steps)
        return [ua.Variant(await self.advance(max(1, min(int(n), 10_000))),
                           ua.VariantType.Int64)]

    async def run_realtime(self, period: float, report_s: float = 0.0) -> None:
        t0, n, last_report = time.monotonic(), 0, time.monotonic()
        while True:
            await self._write_sample()
            n += 1
            if report_s and time.monotonic() - last_report >= report_s:
                last_report = time.monotonic()
                log.info("k = %d; %s", self.k, self.report())
            await asyncio.sleep(max(0.0, t0 + n * period - time.monotonic()))

    async def _write_sample(self) -> None:
        now = max(time.time(), self._last_time + 1e-3)  # strictly increasing per sample
        self._last_time = now
        stamp = datetime.fromtimestamp(now, UTC)
        self.k += 1
        rows = {kind: g.step() for kind, g in self.groups.items()}
        iserver = self.server.iserver
        for i, (kind, row) in enumerate(self.where):
            u, y, x = (a[row] for a in rows[kind])
            steps = self.steps[i]
            steps[_time_key(now)] = (now, u.copy(), y.copy(), x.copy())
            if len(steps) > self.keep:
                del steps[next(iter(steps))]  # the oldest (dicts keep insertion order)
            for name, value in self._served(u, y, x):
                status = self.status.get((i, name), ua.StatusCode(ua.StatusCodes.Good))
                dv = ua.DataValue(ua.Variant(float(value), ua.VariantType.Double),
                                  StatusCode=status, SourceTimestamp=stamp, ServerTimestamp=stamp)
                await iserver.write_attribute_value(ua.NodeId(f"Plant{i + 1}.{name}", self.ns), dv)

    def _served(self, u, y, x) -> list[tuple[str, float]]:
        """One plant's sample as (node name, value): inputs in the served units, outputs,
        true states."""
        pc, f = self.cls, self.unit_factors
        return [*((n, v * f.get(n, 1.0)) for n, v in zip(pc.input_names, u, strict=True)),
                *zip(pc.output_names, y, strict=True),
                *((f"{n}_true", v) for n, v in zip(pc.state_names, x, strict=True))]

    def set_status(self, i: int, name: str, status: int | None) -> None:
        """From the next sample on, plant ``i``'s node ``name`` carries ``status`` (a
        ``ua.StatusCodes`` value; None: Good again). A Bad status writes no value."""
        if status is None:
            self.status.pop((i, name), None)
        else:
            self.status[(i, name)] = ua.StatusCode(status)

    # --- what the bridge wrote --------------------------------------------------------------

    async def _on_write(self, event, dispatcher) -> None:
        by_plant: dict[int, dict] = {}
        for wv, res in zip(event.request_params.NodesToWrite, event.response_params, strict=True):
            ident = wv.NodeId.Identifier
            if wv.NodeId.NamespaceIndex != self.ns or not isinstance(ident, str) or \
                    not res.is_good() or "." not in ident:
                continue
            obj, name = ident.split(".", 1)
            if not obj.startswith("Plant") or name not in self.write_nodes:
                continue
            rec = by_plant.setdefault(int(obj[5:]) - 1, {})
            rec[name] = wv.Value.Value.Value if wv.Value.Value is not None else None
            ts = wv.Value.SourceTimestamp
            rec["source_time"] = ts.timestamp() if ts else None
        for i, rec in by_plant.items():
            if 0 <= i < self.n:
                self.writes[i].append(rec)

    def estimates(self, i: int) -> list[dict]:
        """Plant ``i``'s estimate writes in order (those with the first state's ``_hat``)."""
        first = f"{self.cls.state_names[0]}_hat"
        return [w for w in self.writes[i] if first in w]

    def step_at(self, i: int, source_time: float) -> tuple | None:
        """Plant ``i``'s sample ``(time, u, y, x)`` whose source timestamp is ``source_time``
        (to within a millisecond: OPC UA times are 100 ns ticks)."""
        key = _time_key(source_time)
        for k in (key, key - 1, key + 1):  # a DateTime is 100 ns ticks: rounding
            s = self.steps[i].get(k)
            if s is not None and abs(s[0] - source_time) < 5e-4:
                return s
        return None

    def report(self) -> str:
        names = self.cls.state_names
        parts = []
        for i in range(self.n):
            err = []
            for w in self.estimates(i)[-1000:]:
                s = w.get("source_time") and self.step_at(i, w["source_time"])
                if s and all(isinstance(w.get(f"{x}_hat"), float) for x in names):
                    err.append([w[f"{x}_hat"] - s[3][j] for j, x in enumerate(names)])
            if err:
                rmse = np.sqrt(np.mean(np.square(err), axis=0))
                per = " ".join(f"{x} {r:.2f}" for x, r in zip(names, rmse, strict=True))
                parts.append(f"Plant{i + 1} ({self.kinds[i]}): {len(err)} estimates, RMSE {per}")
            else:
                parts.append(f"Plant{i + 1} ({self.kinds[i]}): no estimates yet")
        return "; ".join(parts)


def _unit_factors(pc: PlantClass, f200_unit: str) -> dict[str, float]:
    """Served value = class value * factor, by input name: F200 in ``f200_unit`` (the
    evaporator's option; another class serves every input in its own unit)."""
    if f200_unit not in F200_UNITS:
        raise ValueError(f"f200_unit {f200_unit!r}: one of {', '.join(F200_UNITS)}")
    if pc.name != "evaporator" or "F200" not in pc.input_names:
        if f200_unit != "kg/min":
            raise ValueError(f"--f200-unit is the evaporator's (its F200 input); plant class "
                             f"{pc.name!r} serves its inputs in their own units "
                             f"({', '.join(f'{v.name} [{v.unit}]' for v in pc.inputs)})")
        return {}
    return {"F200": F200_UNITS[f200_unit]}


def _time_key(t: float) -> int:
    """A sample's time [s] as an integer of 0.1 ms (samples are at least 1 ms apart)."""
    return round(t * 1e4)


class _OneUser(UserManager):
    """One user name and password (its SHA-256 compared in constant time); no anonymous."""

    def __init__(self, user: str, digest: bytes):
        self.user, self.digest = user, digest

    def get_user(self, iserver, username=None, password=None, certificate=None):
        if username is None or password is None:
            return None
        ok_user = hmac.compare_digest(username.encode(), self.user.encode())
        given = password.encode() if isinstance(password, str) else bytes(password)
        ok_pw = hmac.compare_digest(hashlib.sha256(given).digest(), self.digest)
        return User(role=UserRole.User) if ok_user and ok_pw else None


class _TrustDirValidator:
    """Client certificates must be in ``trust`` (re-read at each connection, so a file moved
    there is trusted without a restart); a refused one is saved to ``rejected/`` beside it."""

    def __init__(self, trust: Path, rejected: list[Path]):
        self.trust, self.rejected_log = trust, rejected
        self.rejected_dir = trust.parent / "rejected"

    async def __call__(self, cert, app_description) -> None:
        store = TrustStore([self.trust], [])
        await store.load()
        opts = CertificateValidatorOptions.TRUSTED_VALIDATION | \
            CertificateValidatorOptions.PEER_CLIENT
        try:
            await CertificateValidator(opts, store).validate(cert, app_description)
        except Exception:
            self.rejected_dir.mkdir(parents=True, exist_ok=True)
            path = self.rejected_dir / f"client-{thumbprint(der(cert))}.der"
            path.write_bytes(der(cert))
            self.rejected_log.append(path)
            log.error("refused a client certificate (%s): it is not in %s. If it is your "
                      "bridge's, trust it: move %s into %s", describe(cert), self.trust, path,
                      self.trust)
            raise


def write_map(path: Path, srv: PlantServer, service: str, backend: str | None,
              period_s: float, session_prefix: str) -> None:
    """A bridge map file for these plants (no [security]: add it for an encrypted server)."""
    lines = ["# Written by python -m clients.opcua_plant --write-map; format: docs/opcua.md",
             "[bridge]", f'server = "{srv.url.rstrip("/")}"', f"period_s = {period_s}",
             "stale_s = 5.0", f'service = "{service}"', ""]
    cert = srv.security[0]
    if cert is not None:  # the bridge's own pair and the user are the operator's to fill in
        lines += ["[security]  # the plant serves Basic256Sha256 only",
                  '# certificate = "pki/bridge-cert.der"', '# private_key = "pki/bridge-key.pem"',
                  f'server_certificate = "{cert.resolve()}"',
                  *([f'user = "{srv.user}"', 'password_env = "EVAP_OPCUA_PASSWORD"']
                    if srv.user else []), ""]
    pc = srv.cls
    spec = json.dumps(registry.spec_of(pc))  # a built-in name or the file's absolute path
    for i in range(srv.n):
        node = functools.partial(srv.node_id, i)
        lines += ["[[plant]]", f'session = "{session_prefix}{i + 1}"', f"plant = {spec}"]
        if backend:
            lines.append(f'backend = "{backend}"')
        lines += [_nodes("u", [_input_node(node(n), srv.unit_factors.get(n, 1.0))
                               for n in pc.input_names], pc.inputs),
                  _nodes("y", [f'"{node(n)}"' for n in pc.output_names], pc.outputs),
                  _nodes("x_hat", [f'"{node(x + "_hat")}"' for x in pc.state_names], pc.states),
                  _nodes("x_std", [f'"{node(x + "_std")}"' for x in pc.state_names], pc.states,
                         "one standard deviation"),
                  *(f'{name} = "{node(name)}"' for name in BRIDGE_NODES), ""]
    path.write_text("\n".join(lines))


def _input_node(node_id: str, factor: float) -> str:
    """An input node of the map: with the scale back to the class's unit when it is served in
    another."""
    return f'"{node_id}"' if factor == 1.0 else f'{{node = "{node_id}", scale = {1.0 / factor!r}}}'


def _nodes(key: str, items: list[str], variables, what: str = "") -> str:
    """``key = [...]`` with a comment naming the class's variables and units, in order."""
    names = ", ".join(f"{v.name} [{v.unit}]" if v.unit else v.name for v in variables)
    return f"{key} = [{', '.join(items)}]  # {names}{'; ' + what if what else ''}"


def _secret(env: str | None, file: Path | None) -> str | None:
    if env:
        value = os.environ.get(env)
        if not value:
            raise SystemExit(f"error: --password-env {env}: the variable is not set")
        return value
    if file:
        return file.read_text().strip()
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m clients.opcua_plant",
        description="Serve simulated plants of a class over OPC UA (one object Plant<i> per "
                    "plant: its inputs, outputs, true state <state>_true, and nodes for the "
                    "bridge's estimates <state>_hat, <state>_std; the evaporator's: P100, "
                    "F200, P2, X2_true, ...). See docs/opcua.md.")
    p.add_argument("--plant", default=registry.DEFAULT,
                   help="the plants' class: a built-in name "
                        f"({', '.join(registry.BUILTIN)}) or a plant-class file")
    p.add_argument("--plants", type=int, default=1, help="how many plants")
    p.add_argument("--inputs", default="prbs",
                   help=f"input kind(s) of SPEC 1.4, comma-separated, cycled over the plants "
                        f"({', '.join(INPUT_KINDS)})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (loopback)")
    p.add_argument("--port", type=int, default=4840)
    p.add_argument("--period", type=float, default=None,
                   help="seconds between samples (default the class's Ts: the evaporator's "
                        "1 s, the quadruple tank's 5 s)")
    p.add_argument("--clock", choices=["realtime", "manual"], default="realtime",
                   help="manual: step only when the Plants.Advance(n) method is called")
    p.add_argument("--f200-unit", choices=list(F200_UNITS), default="kg/min",
                   help="the evaporator only: unit of the F200 node (the class's is kg/min)")
    p.add_argument("--write-map", type=Path, help="write a bridge map file for these plants")
    p.add_argument("--service", default="http://127.0.0.1:8000", help="(for --write-map)")
    p.add_argument("--backend", default="meta_filter", help="(for --write-map)")
    p.add_argument("--session-prefix", default="plant", help="(for --write-map)")
    p.add_argument("--certificate", type=Path, help="server certificate (DER or PEM): serve "
                   "Basic256Sha256 only")
    p.add_argument("--private-key", type=Path)
    p.add_argument("--trust", type=Path, help="directory of trusted client certificates")
    p.add_argument("--application-uri", default=APPLICATION_URI)
    p.add_argument("--user", help="require this user name")
    p.add_argument("--password-env", help="environment variable holding the user's password")
    p.add_argument("--password-file", type=Path, help="file holding the user's password")
    p.add_argument("--report-s", type=float, default=30.0,
                   help="log the estimates' RMSE against the true state this often (0: never)")
    p.add_argument("--keep", type=int, default=KEEP,
                   help="samples and estimate writes remembered per plant (for that report)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("asyncua").setLevel(logging.ERROR)
    kinds = tuple(k.strip() for k in a.inputs.split(",") if k.strip())
    bad = [k for k in kinds if k not in INPUT_KINDS]
    if bad or not kinds:
        p.error(f"--inputs {a.inputs!r}: kinds are {', '.join(INPUT_KINDS)}")
    if bool(a.certificate) != bool(a.private_key):
        p.error("--certificate and --private-key go together")
    if a.trust and not a.certificate:
        p.error("--trust needs --certificate (client certificates are checked on encrypted "
                "connections only)")
    password = _secret(a.password_env, a.password_file)
    if bool(a.user) != bool(password):
        p.error("--user needs --password-env or --password-file")
    try:
        pc = registry.load(a.plant)
    except PlantClassError as exc:
        p.error(f"--plant {a.plant}: {exc}")
    a.period = pc.Ts if a.period is None else a.period
    if a.plants < 1 or a.keep < 1 or not math.isfinite(a.period) or a.period <= 0:
        p.error("--plants >= 1, --keep >= 1 and --period > 0")
    try:
        srv = PlantServer(a.plants, a.port, a.host, kinds, a.seed, a.f200_unit, a.certificate,
                          a.private_key, a.trust, a.user, password, a.application_uri, a.keep,
                          plant=pc)
    except ValueError as exc:  # --f200-unit for another class, node names that collide
        p.error(str(exc))
    return asyncio.run(_serve(srv, a))


async def _serve(srv: PlantServer, a) -> int:
    await srv.start()
    if a.write_map:
        write_map(a.write_map, srv, a.service, a.backend, a.period, a.session_prefix)
        log.info("wrote the bridge's map file %s", a.write_map)
    try:
        if a.clock == "realtime":
            await srv.run_realtime(a.period, a.report_s)
        else:
            await srv.advance()  # a first sample, so every node has a value
            await asyncio.Event().wait()
    finally:
        await srv.stop()
    return 0
