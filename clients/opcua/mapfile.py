"""The bridge's map file (SPEC 10): TOML read with ``tomllib``, checked, turned into dataclasses.

    [bridge]
    server = "opc.tcp://127.0.0.1:4840"      # the plant's OPC UA server
    period_s = 1.0                           # the sampling clock
    stale_s = 5.0                            # values older than this make a gap (0: off)
    service = "http://127.0.0.1:8000"        # the estimation service's REST URL
    api_key_env = "EVAP_API_KEY"             # or api_key_file = "...", or api_key = "..."
    # or over Zenoh: service = "tcp/127.0.0.1:7447" (or "tls/..."), and optionally
    # zenoh_mode = "client", zenoh_user = "plant7", zenoh_password_env = "EVAP_ZENOH_PASSWORD",
    # zenoh_config = "zenoh.json5" (the rest: a TLS endpoint's root_ca_certificate)

    [security]                               # optional: Basic256Sha256, user and password
    certificate = "pki/bridge-cert.der"
    private_key = "pki/bridge-key.pem"
    server_certificate = "pki/plant-cert.der"
    user = "bridge"
    password_env = "EVAP_OPCUA_PASSWORD"

    [[plant]]
    session = "evap-7"
    plant = "evaporator"                     # its class: a built-in name or a plant-class file
    backend = "meta_filter"
    u = ["ns=2;s=Plant7.P100", {node = "ns=2;s=Plant7.F200", scale = 16.6667}]
    y = ["ns=2;s=Plant7.P2"]
    x_hat = ["ns=2;s=Plant7.X2_hat", "ns=2;s=Plant7.P2_hat"]
    x_std = ["ns=2;s=Plant7.X2_std", "ns=2;s=Plant7.P2_std"]   # optional, one standard deviation
    in_support = "ns=2;s=Plant7.in_support"                      # optional, like k, status, gaps

A plant's class (``plant``, default the evaporator) says how many nodes each list holds:
``u`` one per input, ``y`` one per output, ``x_hat``, ``x_std`` (and ``x_band95``) one per
state, in the class's order; a list of another length is an error naming the class's
variables. Every key is checked (an unknown key is an error: a typo must not silently do
nothing), and every error names the file, the table and the key. Relative paths are relative
to the map file. Secrets (the access key, the OPC UA password) are held in :class:`Secret`,
which never prints its value. docs/opcua.md is the reference of every key.

Imports the standard library, asyncua's NodeId parser and :mod:`plants.registry` (the
classes' declarations: names and lengths).
"""

from __future__ import annotations

import ipaddress
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from asyncua import ua

from plants import registry
from plants.declaration import PlantClass, PlantClassError

BACKENDS = ("meta_filter", "ekf", "ekf_augmented")
SESSION_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")  # the service's pattern (service.wire.schemas)


class MapError(ValueError):
    """The map file is not usable; the message says where and what to change."""


class Secret:
    """A secret string that never shows itself in a repr, a log line or a traceback."""

    __slots__ = ("_value",)

    def __init__(self, value: str):
        self._value = value

    def reveal(self) -> str:
        return self._value

    def __repr__(self) -> str:
        return "Secret(***)"

    __str__ = __repr__


@dataclass(frozen=True)
class InputNode:
    """A node the bridge reads; its value in the class's units is ``scale * value + offset``."""

    node: str
    scale: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class PlantMap:
    session: str
    backend: str | None  # None: the service's default backend
    params: dict[str, float] | None
    server: str
    u: tuple[InputNode, ...]  # one per input of the class, in its order (its units)
    y: tuple[InputNode, ...]  # one per output
    x_hat: tuple[str, ...]  # one per state
    x_std: tuple[str, ...] | None  # one standard deviation per state, same units
    in_support: str | None
    k: str | None
    status: str | None  # JSON text: the plant's counters and state
    gaps: str | None  # the number of gaps
    stale_s: float
    plant_class: PlantClass = registry.builtin(registry.DEFAULT)
    x_band95: tuple[str, ...] | None = None  # 95 % half-widths (1.96 standard deviations)

    @property
    def plant(self) -> str:
        """The class's name: what the service knows it by (``"plant"`` of POST /sessions)."""
        return self.plant_class.name

    def read_nodes(self) -> list[InputNode]:
        return [*self.u, *self.y]

    def write_nodes(self) -> list[str]:
        out = [*self.x_hat, *(self.x_std or ()), *(self.x_band95 or ())]
        return out + [n for n in (self.in_support, self.k, self.status, self.gaps) if n]


@dataclass(frozen=True)
class Security:
    policy: str  # "Basic256Sha256"
    mode: str  # "SignAndEncrypt" or "Sign"
    certificate: Path | None
    private_key: Path | None
    server_certificates: tuple[Path, ...]  # the server certificates trusted
    rejected_dir: Path  # an untrusted server certificate is saved here, to inspect
    application_uri: str
    user: str | None
    password: Secret | None

    @property
    def encrypted(self) -> bool:
        return self.policy != "None"


@dataclass(frozen=True)
class BridgeConfig:
    path: Path
    period_s: float
    stale_s: float
    service: str  # a REST URL, or a Zenoh endpoint (tcp/..., tls/...)
    api_key: Secret | None
    buffer: int  # ticks held per plant while the service is unreachable
    max_batch: int  # samples in one request at most (a backlog is sent in batches)
    request_timeout_s: float
    reconnect_min_s: float
    reconnect_max_s: float
    publish_ms: float  # the subscription's publishing interval
    security: Security
    plants: tuple[PlantMap, ...]
    zenoh_mode: str = "client"
    zenoh_user: str | None = None
    zenoh_password: Secret | None = None
    zenoh_config: Path | None = None

    @property
    def over_zenoh(self) -> bool:
        return self.service.startswith(ZENOH_SCHEMES)

    def servers(self) -> list[str]:
        return list(dict.fromkeys(p.server for p in self.plants))


_BRIDGE_KEYS = {"server", "period_s", "stale_s", "service", "api_key", "api_key_env",
                "api_key_file", "buffer", "max_batch", "request_timeout_s", "reconnect_min_s",
                "reconnect_max_s", "publish_ms", "allow_insecure_http", "zenoh_mode",
                "zenoh_user", "zenoh_password", "zenoh_password_env", "zenoh_password_file",
                "zenoh_config"}
ZENOH_SCHEMES = ("tcp/", "tls/", "quic/", "udp/")
_SECURITY_KEYS = {"policy", "mode", "certificate", "private_key", "server_certificate",
                  "rejected_dir", "application_uri", "user", "password", "password_env",
                  "password_file"}
_PLANT_KEYS = {"session", "plant", "backend", "params", "server", "u", "y", "x_hat", "x_std",
               "x_band95", "in_support", "k", "status", "gaps", "stale_s"}
DEFAULT_APPLICATION_URI = "urn:evap-metafilter:opcua-bridge"


def load(path: str | Path) -> BridgeConfig:
    """Read and check the map file at ``path``; raises :class:`MapError`."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except OSError as exc:
        raise MapError(f"cannot read the map file {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise MapError(f"{path}: not valid TOML: {exc}") from None
    return parse(doc, path)


def parse(doc: dict[str, Any], path: Path) -> BridgeConfig:
    where = str(path)
    _known(doc, {"bridge", "security", "plant"}, where)
    bridge = _table(doc, "bridge", where, required=True)
    _known(bridge, _BRIDGE_KEYS, f"{where} [bridge]")
    here = f"{where} [bridge]"
    server = _opc_url(_get(bridge, "server", str, here, None), f"{here} server")
    period_s = _positive(_get(bridge, "period_s", (int, float), here, 1.0), f"{here} period_s")
    stale_s = _non_negative(_get(bridge, "stale_s", (int, float), here, 5.0), f"{here} stale_s")
    service = _get(bridge, "service", str, here, "http://127.0.0.1:8000")
    api_key = _secret(bridge, "api_key", path, here)
    zenoh = _zenoh(bridge, service, api_key, path, here)
    if not zenoh:
        parsed = urlparse(service)
        if parsed.scheme not in ("http", "https") or not parsed.hostname:
            raise MapError(f"{here} service = {service!r}: expected http://HOST:PORT, "
                           "https://..., or a Zenoh endpoint tcp/HOST:PORT or tls/HOST:PORT")
        if (api_key and parsed.scheme == "http" and not _loopback(parsed.hostname)
                and not _get(bridge, "allow_insecure_http", bool, here, False)):
            raise MapError(f"{here}: the access key would cross the network in clear to "
                           f"{parsed.hostname}: use an https:// service URL (or set "
                           "allow_insecure_http = true if the link is protected otherwise)")
    security = _security(doc, path)
    plants_raw = doc.get("plant")
    if not isinstance(plants_raw, list) or not plants_raw:
        raise MapError(f"{where}: no [[plant]] table: map at least one plant")
    plants = tuple(_plant(p, i, server, stale_s, path) for i, p in enumerate(plants_raw, 1))
    seen: set[str] = set()
    for p in plants:
        if zenoh and p.params:
            raise MapError(f"{where}: session {p.session!r} has params, which only the REST "
                           "service takes (a session created over Zenoh has the nominal "
                           "plant): use the service's URL, or create the session over REST "
                           "first")
        if p.session in seen:
            raise MapError(f"{where}: session {p.session!r} is mapped twice: one plant, one "
                           "session")
        seen.add(p.session)
        if security.user and not security.encrypted and not _loopback(urlparse(p.server).hostname):
            raise MapError(f"{where} [security]: a password for {p.server} without encryption: "
                           "set policy = \"Basic256Sha256\" (the default when certificates are "
                           "given)")
    cfg = BridgeConfig(
        path=path, period_s=float(period_s), stale_s=float(stale_s), service=service.rstrip("/"),
        api_key=api_key, buffer=_count(bridge, "buffer", here, 3600),
        max_batch=_count(bridge, "max_batch", here, 100),
        request_timeout_s=_positive(_get(bridge, "request_timeout_s", (int, float), here, 10.0),
                                    f"{here} request_timeout_s"),
        reconnect_min_s=_positive(_get(bridge, "reconnect_min_s", (int, float), here, 0.5),
                                  f"{here} reconnect_min_s"),
        reconnect_max_s=_positive(_get(bridge, "reconnect_max_s", (int, float), here, 30.0),
                                  f"{here} reconnect_max_s"),
        publish_ms=_positive(_get(bridge, "publish_ms", (int, float), here,
                                  min(100.0, 250.0 * period_s)), f"{here} publish_ms"),
        security=security, plants=plants, **zenoh)
    if cfg.reconnect_max_s < cfg.reconnect_min_s:
        raise MapError(f"{here}: reconnect_max_s must be >= reconnect_min_s")
    return cfg


def _security(doc: dict, path: Path) -> Security:
    here = f"{path} [security]"
    sec = _table(doc, "security", str(path), required=False) or {}
    _known(sec, _SECURITY_KEYS, here)
    cert = _path(sec, "certificate", path, here)
    key = _path(sec, "private_key", path, here)
    policy = _get(sec, "policy", str, here, "Basic256Sha256" if cert else "None")
    if policy not in ("None", "Basic256Sha256"):
        raise MapError(f"{here} policy = {policy!r}: supported are \"Basic256Sha256\" and "
                       "\"None\"")
    mode = _get(sec, "mode", str, here, "SignAndEncrypt")
    if mode not in ("SignAndEncrypt", "Sign"):
        raise MapError(f"{here} mode = {mode!r}: \"SignAndEncrypt\" or \"Sign\"")
    raw = sec.get("server_certificate", [])
    raw = [raw] if isinstance(raw, str) else raw
    if not isinstance(raw, list) or not all(isinstance(r, str) for r in raw):
        raise MapError(f"{here} server_certificate: a file name or a list of file names")
    trusted = tuple(_resolve(r, path) for r in raw)
    if policy != "None":
        if not (cert and key):
            raise MapError(f"{here}: policy {policy} needs certificate and private_key (make a "
                           "pair with python -m clients.opcua.certs)")
        if not trusted:
            raise MapError(f"{here}: policy {policy} needs server_certificate: the plant "
                           "server's certificate file the bridge trusts (connect once without "
                           "it and the bridge saves what the server presents, to inspect)")
        for f in (cert, key, *trusted):
            if not f.is_file():
                raise MapError(f"{here}: no file {f}")
    rejected = _path(sec, "rejected_dir", path, here) or path.parent / "pki" / "rejected"
    user = _get(sec, "user", str, here, None)
    password = _secret(sec, "password", path, here)
    if bool(user) != bool(password):
        raise MapError(f"{here}: user and password (password_env or password_file) go together")
    return Security(policy, mode, cert, key, trusted, rejected,
                    _get(sec, "application_uri", str, here, DEFAULT_APPLICATION_URI), user,
                    password)


def _plant(p: object, i: int, server: str | None, stale_s: float, path: Path) -> PlantMap:
    where = str(path)
    here = f"{where} [[plant]] #{i}"
    if not isinstance(p, dict):
        raise MapError(f"{here}: a table expected")
    _known(p, _PLANT_KEYS, here)
    session = _get(p, "session", str, here, None)
    if not session or not SESSION_ID.match(session):
        raise MapError(f"{here} session = {session!r}: 1 to 64 of A-Z a-z 0-9 _ . -")
    here = f"{where} [[plant]] session {session!r}"
    backend = _get(p, "backend", str, here, None)
    if backend is not None and backend not in BACKENDS:
        raise MapError(f"{here} backend = {backend!r}: one of {', '.join(BACKENDS)}")
    cls = _plant_class(p, path, here)
    params = _get(p, "params", dict, here, None)
    if params is not None and not all(isinstance(v, int | float) and not isinstance(v, bool)
                                      for v in params.values()):
        raise MapError(f"{here} params: numbers only, e.g. params = {{UA2 = 7.1}}")
    if params:
        try:
            cls.param_vector(params)
        except ValueError as exc:
            raise MapError(f"{here} params: {exc} (plant class {cls.name!r})") from None
    srv = _opc_url(_get(p, "server", str, here, server), f"{here} server")
    if srv is None:
        raise MapError(f"{here}: no server: set [bridge] server or the plant's own server")
    u = tuple(_input(v, f"{here} u[{j}]")
              for j, v in enumerate(_list(p, "u", cls, cls.input_names, "input", here)))
    y = tuple(_input(v, f"{here} y[{j}]")
              for j, v in enumerate(_list(p, "y", cls, cls.output_names, "output", here)))

    def per_state(key: str) -> tuple[str, ...]:
        return tuple(_node(v, f"{here} {key}[{j}]")
                     for j, v in enumerate(_list(p, key, cls, cls.state_names, "state", here)))

    x_hat = per_state("x_hat")
    x_std = per_state("x_std") if "x_std" in p else None
    x_band95 = per_state("x_band95") if "x_band95" in p else None
    singles = {name: _node(p[name], f"{here} {name}") if name in p else None
               for name in ("in_support", "k", "status", "gaps")}
    own_stale = _non_negative(_get(p, "stale_s", (int, float), here, stale_s), f"{here} stale_s")
    plant = PlantMap(session, backend, {k: float(v) for k, v in params.items()} if params else
                     None, srv, u, y, x_hat, x_std, stale_s=float(own_stale), plant_class=cls,
                     x_band95=x_band95, **singles)
    nodes = [n.node for n in plant.read_nodes()] + plant.write_nodes()
    dup = {n for n in nodes if nodes.count(n) > 1}
    if dup:
        raise MapError(f"{here}: node(s) used twice: {', '.join(sorted(dup))}")
    return plant


def _input(v: object, here: str) -> InputNode:
    if isinstance(v, str):
        return InputNode(_node(v, here))
    if isinstance(v, dict):
        _known(v, {"node", "scale", "offset"}, here)
        node = _node(v.get("node"), f"{here} node")
        scale = _get(v, "scale", (int, float), here, 1.0)
        offset = _get(v, "offset", (int, float), here, 0.0)
        if scale == 0:
            raise MapError(f"{here} scale = 0: the class's value would not depend on the node")
        return InputNode(node, float(scale), float(offset))
    raise MapError(f"{here}: a node id string or {{node = ..., scale = ..., offset = ...}}")


def _node(v: object, here: str) -> str:
    if not isinstance(v, str):
        raise MapError(f"{here}: a node id string such as \"ns=2;s=Plant7.P2\"")
    try:
        return ua.NodeId.from_string(v).to_string()  # one spelling per node
    except Exception:
        raise MapError(f"{here} = {v!r}: not an OPC UA node id (e.g. \"ns=2;s=Plant7.P2\" or "
                       "\"ns=2;i=1005\")") from None


def _plant_class(p: dict, path: Path, here: str) -> PlantClass:
    """The plant's class: a built-in name, or a plant-class file relative to the map."""
    spec = _get(p, "plant", str, here, registry.DEFAULT)
    is_file = spec.endswith(".py") or "/" in spec or os.sep in spec  # else a class's name
    try:
        return registry.load(_resolve(spec, path) if is_file else spec)
    except PlantClassError as exc:
        raise MapError(f"{here} plant = {spec!r}: {exc}") from None


def _list(p: dict, key: str, cls: PlantClass, names: tuple[str, ...], what: str,
          here: str) -> list:
    """The list of nodes ``key``: one per ``what`` of the class (``names``, in order)."""
    n, v = len(names), p.get(key)
    if not isinstance(v, list) or len(v) != n:
        got = f"{len(v)} given" if isinstance(v, list) else "none given" if v is None else \
            f"got {type(v).__name__}"
        raise MapError(f"{here} {key}: a list of {n} node(s) expected, one per {what} of plant "
                       f"class {cls.name!r} ({', '.join(names)}), in that order; {got}")
    return v


def _known(t: dict, keys: set[str], here: str) -> None:
    unknown = sorted(set(t) - keys)
    if unknown:
        raise MapError(f"{here}: unknown key(s) {', '.join(unknown)}; known: "
                       f"{', '.join(sorted(keys))}")


def _table(doc: dict, key: str, where: str, required: bool) -> dict | None:
    v = doc.get(key)
    if v is None and not required:
        return None
    if not isinstance(v, dict):
        raise MapError(f"{where}: a [{key}] table is required")
    return v


def _get(t: dict, key: str, types, here: str, default):
    if key not in t:
        return default
    v = t[key]
    if isinstance(v, bool) and types is not bool:
        raise MapError(f"{here} {key}: {v!r} is a boolean")
    if not isinstance(v, types):
        raise MapError(f"{here} {key} = {v!r}: wrong type")
    return v


def _positive(v: float, here: str) -> float:
    if not v > 0:
        raise MapError(f"{here} = {v}: must be > 0")
    return float(v)


def _non_negative(v: float, here: str) -> float:
    if not v >= 0:
        raise MapError(f"{here} = {v}: must be >= 0")
    return float(v)


def _count(t: dict, key: str, here: str, default: int) -> int:
    v = _get(t, key, int, here, default)
    if v < 1:
        raise MapError(f"{here} {key} = {v}: must be >= 1")
    return v


def _opc_url(v: str | None, here: str) -> str | None:
    if v is not None and not (v.startswith("opc.tcp://") and urlparse(v).hostname):
        raise MapError(f"{here} = {v!r}: an OPC UA URL such as opc.tcp://127.0.0.1:4840")
    return v


def _resolve(name: str, path: Path) -> Path:
    p = Path(os.path.expanduser(name))
    return p if p.is_absolute() else path.parent / p


def _path(t: dict, key: str, path: Path, here: str) -> Path | None:
    v = _get(t, key, str, here, None)
    return None if v is None else _resolve(v, path)


def _zenoh(bridge: dict, service: str, api_key: Secret | None, path: Path, here: str) -> dict:
    """The Zenoh settings of a ``service`` that is a Zenoh endpoint ({} for a REST URL)."""
    named = sorted(k for k in bridge if k.startswith("zenoh_"))
    if not service.startswith(ZENOH_SCHEMES):
        if named:
            raise MapError(f"{here} {named[0]}: Zenoh settings, but service = {service!r} is "
                           "a REST URL: give a Zenoh endpoint (tcp/HOST:PORT) or drop them")
        return {}
    _, _, address = service.partition("/")
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not host or "," in service:
        raise MapError(f"{here} service = {service!r}: a Zenoh endpoint is tcp/HOST:PORT (or "
                       "tls/, quic/, udp/), one endpoint")
    if api_key is not None:
        raise MapError(f"{here}: api_key is the REST service's; over Zenoh the service knows "
                       "its plants by Zenoh user: give zenoh_user and zenoh_password_env")
    mode = _get(bridge, "zenoh_mode", str, here, "client")
    if mode not in ("client", "peer"):
        raise MapError(f"{here} zenoh_mode = {mode!r}: \"client\" (to a router, or to the "
                       "service itself) or \"peer\"")
    user = _get(bridge, "zenoh_user", str, here, None)
    password = _secret(bridge, "zenoh_password", path, here)
    if (user is None) != (password is None):
        raise MapError(f"{here}: give zenoh_user and zenoh_password (or _env, _file) together")
    if password is not None and not service.startswith(("tls/", "quic/")) \
            and not _loopback(host.strip("[]")):
        raise MapError(f"{here}: the Zenoh password would cross the network in clear to "
                       f"{host}: use a tls/ endpoint")
    config = _get(bridge, "zenoh_config", str, here, None)
    config_path = _resolve(config, path) if config is not None else None
    if config_path is not None and not config_path.is_file():
        raise MapError(f"{here} zenoh_config: no file {config_path}")
    return {"zenoh_mode": mode, "zenoh_user": user, "zenoh_password": password,
            "zenoh_config": config_path}


def _secret(t: dict, key: str, path: Path, here: str) -> Secret | None:
    """``key`` (in the file: the file should then be readable by its owner alone),
    ``key_env`` (an environment variable's name) or ``key_file`` (a file's first line)."""
    given = [k for k in (key, f"{key}_env", f"{key}_file") if k in t]
    if len(given) > 1:
        raise MapError(f"{here}: give one of {', '.join(given)}")
    if not given:
        return None
    k = given[0]
    v = _get(t, k, str, here, None)
    if k.endswith("_env"):
        value = os.environ.get(v)
        if not value:
            raise MapError(f"{here} {k}: the environment variable {v} is not set")
        return Secret(value)
    if k.endswith("_file"):
        f = _resolve(v, path)
        try:
            value = f.read_text().strip()
        except OSError as exc:
            raise MapError(f"{here} {k}: cannot read {f}: {exc.strerror}") from None
        if not value:
            raise MapError(f"{here} {k}: {f} is empty")
        return Secret(value)
    return Secret(v)


def _loopback(host: str | None) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host or "").is_loopback
    except ValueError:
        return False
