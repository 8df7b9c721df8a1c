"""Zenoh session configuration for the daemon and depth-watch, and the checks on it.

One function builds every ``zenoh.Config`` this project opens
(``session_config``), so the daemon and the shore tool follow the same
rules:

- a Zenoh config file (json5), if given, is the base; relative paths in it
  (the usrpwd dictionary, TLS certificates and keys) are taken relative to
  the file's own folder;
- mode, connect and listen endpoints given explicitly win over the file;
- multicast scouting and gossip are set from explicit flags, off unless
  asked for (``[zenoh] multicast_scouting`` / ``gossip``), whatever the file
  says;
- a node never listens on an endpoint it was not given: Zenoh's per-mode
  default (``tcp/[::]:0`` for a peer, ``tcp/[::]:7447`` for a router, every
  interface) is replaced by no listener at all;
- the transport lease is short (2 s by default) so a frozen vehicle is
  noticed in seconds, not Zenoh's default 10 s.

``check_command_security`` refuses shore commands unless the vehicle's own
session authenticates whoever connects to it (usrpwd dictionary or mutual
TLS) and its access control lets only named users (usernames or
certificate common names) send queries to the command keys.
"""
from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

from .config import resolve_beside
from .errors import CommandError, ConfigError

SCHEMA_VERSION = 1
MODES = ("client", "peer", "router")
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
VEHICLE_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
COMMANDS = ("setpoint", "hold", "resume")

# Paths inside a Zenoh config that name files: resolved relative to the config file.
_PATH_KEYS = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key",
)


# --- the key space -----------------------------------------------------------------
def keys(vehicle: str) -> dict[str, str]:
    base = f"auv/{vehicle}"
    return {
        "telemetry": f"{base}/depth/telemetry",
        "events": f"{base}/depth/events",
        "status": f"{base}/depth/status",
        "alive": f"{base}/alive",
        "cmd": f"{base}/depth/cmd/*",
    }


def vehicle_of(key: str) -> str:
    """The vehicle name in a key auv/<vehicle>/..."""
    parts = str(key).split("/")
    return parts[1] if len(parts) > 1 else "?"


# --- building a session config ---------------------------------------------------------
def _get(zc, key: str) -> Any:
    """A value of a zenoh.Config as Python data (get_json returns JSON text)."""
    try:
        return json.loads(zc.get_json(key))
    except Exception:
        return None


def _put(zc, key: str, value: Any) -> None:
    zc.insert_json5(key, json.dumps(value))


def session_config(*, mode: str | None = None, connect: list[str] | None = None,
                   listen: list[str] | None = None, config_file: str | Path | None = None,
                   lease_s: float | None = 2.0, multicast_scouting: bool = False, gossip: bool = False,
                   user: str | None = None, password: str | None = None, where: str = "zenoh"):
    """A zenoh.Config built by the rules in this module's docstring; raises ConfigError naming ``where``."""
    import zenoh
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"{where}: Zenoh config file {path} does not exist")
        depth = _nesting_depth(path.read_bytes().decode("utf-8", "replace"))
        if depth > MAX_JSON5_DEPTH:      # zenoh's json5 parser overflows its stack (SIGSEGV) at ~10^4 levels
            raise ConfigError(f"{where}: Zenoh config file {path}: objects and arrays nested {depth} deep; "
                              f"at most {MAX_JSON5_DEPTH}")
        try:
            zc = zenoh.Config.from_file(str(path))
        except Exception as e:           # zenoh names the bad key; unknown keys are refused
            raise ConfigError(f"{where}: Zenoh config file {path}: {_one_line(e)}") from None
        for k in _PATH_KEYS:
            v = _get(zc, k)
            if isinstance(v, str) and v and not Path(v).is_absolute():
                _put(zc, k, str((path.parent / v).resolve()))
    else:
        zc = zenoh.Config()
        mode = mode or "client"
        if connect is None:
            connect = [DEFAULT_ROUTER] if mode == "client" else []
    try:
        if mode is not None:
            if mode not in MODES:
                raise ConfigError(f"{where}: Zenoh mode {mode!r}; allowed: {', '.join(MODES)}")
            _put(zc, "mode", mode)
        if connect is not None:
            _put(zc, "connect/endpoints", list(connect))
        if listen is not None:
            _put(zc, "listen/endpoints", list(listen))
        elif isinstance(_get(zc, "listen/endpoints"), dict):
            _put(zc, "listen/endpoints", [])      # Zenoh's default listens on every interface: not here
        _put(zc, "scouting/multicast/enabled", bool(multicast_scouting))
        _put(zc, "scouting/gossip/enabled", bool(gossip))
        if lease_s is not None:
            _put(zc, "transport/link/tx/lease", int(round(lease_s * 1000)))
        if user is not None:
            _put(zc, "transport/auth/usrpwd/user", user)
            _put(zc, "transport/auth/usrpwd/password", password or "")
    except ConfigError:
        raise
    except Exception as e:
        raise ConfigError(f"{where}: bad Zenoh setting: {_one_line(e)}") from None
    return zc


MAX_JSON5_DEPTH = 128
_JSON5_TOKENS = re.compile(r'"(?:\\.|[^"\\])*"|\'(?:\\.|[^\'\\])*\'|//[^\n]*|/\*.*?\*/|[\[\]{}]', re.S)


def _nesting_depth(text: str) -> int:
    """How deep objects and arrays nest in a json5 text (brackets in strings and comments do not count)."""
    depth = top = 0
    for m in _JSON5_TOKENS.finditer(text):
        t = m.group()
        if t in "{[":
            depth += 1
            top = max(top, depth)
        elif t in "}]":
            depth -= 1
    return top


def _one_line(e: BaseException) -> str:
    """Zenoh's parse errors span several lines (a caret diagram): one line for the log."""
    return " ".join(str(e).split())


def effective_mode(zc) -> str:
    m = _get(zc, "mode")
    return m if isinstance(m, str) else "peer"


def endpoints(zc, which: str) -> list[str]:
    v = _get(zc, f"{which}/endpoints")
    if isinstance(v, dict):
        v = v.get(effective_mode(zc), [])
    return [str(x) for x in v or []]


# --- the daemon's [zenoh] section ------------------------------------------------------------
def daemon_session_config(raw: dict, src: Path):
    """The daemon's zenoh.Config from its [zenoh] section (config_file relative to the TOML file)."""
    z = raw["zenoh"]
    cf = z["config_file"]
    return session_config(
        mode=z["mode"], connect=z["connect"], listen=z["listen"],
        config_file=resolve_beside(cf, src) if cf else None, lease_s=z["lease_s"],
        multicast_scouting=z["multicast_scouting"], gossip=z["gossip"], where=f"{src}: [zenoh]")


_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


def _port_problem(ep: str, which: str) -> str | None:
    """What is wrong with the port of an IP endpoint (proto/host:port[?config][#metadata]), or None.
    A listen endpoint may name port 0 (any free port); a connect endpoint may not."""
    proto, _, rest = ep.partition("/")
    if proto not in _IP_PROTOCOLS:
        return None
    addr = rest.split("?", 1)[0].split("#", 1)[0]
    host, colon, port = addr.rpartition(":")
    lo = 0 if which == "listen" else 1
    if not colon or not host:
        return f"expected {proto}/HOST:PORT"
    if not (port.isascii() and port.isdigit() and len(port) <= 5 and lo <= int(port) <= 65535):
        return f"port {port!r} is outside [{lo}, 65535]"
    return None


def check_daemon_zenoh(raw: dict, src: Path) -> None:
    """Checks on [zenoh] beyond the schema's; raises ConfigError naming the file and key."""
    z = raw["zenoh"]
    where = f"{src}: [zenoh]"
    if not VEHICLE_NAME.match(z["vehicle"]):
        raise ConfigError(f"{where} vehicle = {z['vehicle']!r}: not a single key chunk; "
                          f"allowed: letters, digits, '_', '-', '.' (1 to 64)")
    for which in ("connect", "listen"):
        for ep in z[which] or []:
            if "/" not in ep:
                raise ConfigError(f"{where} {which} = {z[which]!r}: {ep!r} is not a Zenoh endpoint "
                                  f"such as tcp/127.0.0.1:7447")
            why = _port_problem(ep, which)
            if why:
                # Zenoh itself only retries such an endpoint for ever ("no session yet").
                raise ConfigError(f"{where} {which} = {z[which]!r}: {ep!r}: {why}")
    sp = raw["setpoint"]["source"]
    if z["commands"] and sp != "zenoh":
        raise ConfigError(f"{where} commands = true needs [setpoint] source = \"zenoh\" (it is {sp!r})")
    if sp == "zenoh" and not z["commands"]:
        raise ConfigError(f"{src}: [setpoint] source = \"zenoh\" needs [zenoh] commands = true")
    zc = daemon_session_config(raw, src)
    if z["commands"]:
        problems = check_command_security(zc, z["vehicle"])
        if problems:
            raise ConfigError(f"{where} commands = true refused: " + "; ".join(problems))


def check_command_security(zc, vehicle: str) -> list[str]:
    """What is missing for shore commands to be accepted only from named, authenticated users.

    The vehicle's own session must (1) listen, so that shore can reach it over
    a link the vehicle authenticated, (2) authenticate every incoming link:
    a usrpwd dictionary or mutual TLS, (3) run access control with default
    deny, and (4) let only subjects that name usernames or certificate
    common names send queries that can reach ``auv/<vehicle>/depth/cmd/*``.
    """
    import zenoh
    out = []
    if not endpoints(zc, "listen"):
        out.append("the vehicle's Zenoh session listens nowhere, so no shore user can authenticate to it "
                   "(set listen endpoints, mode peer or router)")
    elif effective_mode(zc) == "client":
        out.append("a Zenoh client does not accept connections: use mode peer or router")
    dictionary = _get(zc, "transport/auth/usrpwd/dictionary_file")
    mtls = _get(zc, "transport/link/tls/enable_mtls") is True and _get(zc, "transport/link/tls/listen_certificate")
    if not dictionary and not mtls:
        out.append("no authentication: set transport/auth/usrpwd/dictionary_file, or mutual TLS "
                   "(transport/link/tls/enable_mtls with a listen certificate)")
    if dictionary and not Path(dictionary).is_file():
        out.append(f"the usrpwd dictionary_file {dictionary} does not exist")
    acl = _get(zc, "access_control") or {}
    if acl.get("enabled") is not True:
        out.append("access_control is not enabled")
        return out
    if acl.get("default_permission") != "deny":
        out.append("access_control default_permission must be \"deny\"")
    cmd = zenoh.KeyExpr(keys(vehicle)["cmd"])
    rules = {r.get("id"): r for r in acl.get("rules") or []}
    subjects = {s.get("id"): s for s in acl.get("subjects") or []}
    named = 0
    for pol in acl.get("policies") or []:
        for rid in pol.get("rules") or []:
            r = rules.get(rid) or {}
            if r.get("permission") != "allow":
                continue
            if "ingress" not in (r.get("flows") or ["ingress", "egress"]):
                continue
            if "query" not in (r.get("messages") or ["query"]):
                continue
            if not any(_intersects(k, cmd) for k in r.get("key_exprs") or []):
                continue
            for sid in pol.get("subjects") or []:
                s = subjects.get(sid) or {}
                names = [n for n in (s.get("usernames") or []) + (s.get("cert_common_names") or []) if n != "*"]
                if names:
                    named += 1
                else:
                    out.append(f"ACL rule {rid!r} lets subject {sid!r}, which names no username or "
                               f"certificate common name, send queries to {cmd}")
    if named == 0:
        out.append(f"no ACL rule lets a named user send queries to {cmd}")
    return out


def _intersects(k: str, cmd) -> bool:
    import zenoh
    try:
        return zenoh.KeyExpr(k).intersects(cmd)
    except Exception:
        return True          # a key expression Zenoh itself would refuse: treat as covering everything


# --- commands from shore: the wire format -----------------------------------------------------
MAX_COMMAND_BYTES = 1024


def _no_constants(name: str):
    raise ValueError(f"{name} is not a number")


def parse_command(name: str, payload: bytes | None) -> dict:
    """Check a command's name and JSON payload; returns the arguments or raises CommandError.

    setpoint: {"depth_m": <number>} (optionally "schema": 1); hold and resume: {} or no payload.
    """
    if name not in COMMANDS:
        raise CommandError("unknown_command", f"unknown command {name!r}; known: {', '.join(COMMANDS)}")
    raw = payload or b""
    if len(raw) > MAX_COMMAND_BYTES:
        raise CommandError("malformed", f"payload of {len(raw)} bytes; at most {MAX_COMMAND_BYTES}")
    if not raw.strip():
        doc: Any = {}
    else:
        try:
            doc = json.loads(raw.decode("utf-8"), parse_constant=_no_constants)
        except (UnicodeDecodeError, ValueError) as e:
            raise CommandError("malformed", f"payload is not JSON: {e}") from None
    if not isinstance(doc, dict):
        raise CommandError("malformed", f"payload must be a JSON object, got {type(doc).__name__}")
    allowed = {"schema"} | ({"depth_m"} if name == "setpoint" else set())
    unknown = sorted(set(doc) - allowed)
    if unknown:
        raise CommandError("invalid", f"unknown key(s) {', '.join(map(repr, unknown))}; allowed: "
                                      f"{', '.join(sorted(allowed))}")
    if "schema" in doc and (isinstance(doc["schema"], bool) or doc["schema"] != SCHEMA_VERSION):
        raise CommandError("invalid", f"schema {doc['schema']!r} not supported; this vehicle speaks {SCHEMA_VERSION}")
    if name != "setpoint":
        return {}
    if "depth_m" not in doc:
        raise CommandError("invalid", "missing key 'depth_m' (a depth in metres, positive down)")
    z = doc["depth_m"]
    if isinstance(z, bool) or not isinstance(z, (int, float)):
        raise CommandError("invalid", f"depth_m = {z!r}: must be a number")
    try:
        z = float(z)
    except OverflowError:                # an integer literal beyond the float range
        raise CommandError("invalid", f"depth_m = {doc['depth_m']}: not a finite number") from None
    if z != z or z in (float("inf"), float("-inf")):
        raise CommandError("invalid", f"depth_m = {z!r}: not a finite number")
    return {"depth_m": z}


# --- a new session's routes -----------------------------------------------------------------
def wait_matched(entities, timeout_s: float, stop=None) -> bool:
    """Until every publisher or querier in ``entities`` matches (the router has told this
    session of a subscriber or queryable on its key), at most timeout_s; True when matched.

    zenoh.open() returns before that exchange is done, and a put or a get in between finds no
    route.  A querier on a wildcard key never reports a match, so a wildcard query waits the
    whole bound.  ``stop`` (a threading.Event) ends the wait early."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            if all(e.matching_status.matching for e in entities):
                return True
        except Exception:               # a session closing under us: go on without routes
            return False
        left = end - time.monotonic()
        if left <= 0 or (stop is not None and stop.is_set()):
            return False
        if stop is not None:
            stop.wait(min(0.01, left))
        else:
            time.sleep(min(0.01, left))


def query(session, key: str, payload: str | None, timeout_s: float, routes_s: float):
    """One query as shore sends it: the routes to the key's queryables awaited (at most
    routes_s, see wait_matched), then the replies within timeout_s, as zenoh Reply objects."""
    q = session.declare_querier(key, timeout=timeout_s)
    try:
        wait_matched([q], routes_s)
        return list(q.get() if payload is None else q.get(payload=payload))
    finally:
        q.undeclare()


def _parse_reply(text: str, key: str | None) -> dict:
    try:
        doc = json.loads(text)
    except ValueError:
        doc = {"reason": text}
    if key:
        doc.setdefault("key", key)
    return doc if isinstance(doc, dict) else {"reply": doc}


def split_replies(replies) -> tuple[list[dict], list[dict]]:
    """(ok replies, error replies) as parsed JSON, each ok one with the key that replied."""
    oks, errs = [], []
    for r in replies:
        if r.ok is not None:
            oks.append(_parse_reply(r.ok.payload.to_string(), str(r.ok.key_expr)))
        else:
            errs.append(_parse_reply(r.err.payload.to_string(), None))
    return oks, errs
