"""The hub's security: CURVE keys for the node link, a ZAP handler that admits only authorised nodes, and the
bearer-token guard of the HTTP API. docs/security.md is the operator's guide.

Node link (ZeroMQ CURVE, RFC 26 + ZAP, RFC 27). `mocap-hub keys DIR NODE...` (`create_keys`) writes:

    DIR/                      0700
      hub.key                 the hub's public key: copy to every node (--curve-server-key)
      hub.key_secret          the hub's key pair: stays on the hub
      nodes/NODE.key_secret   a node's key pair: copy to that node only (--curve-secret-key)
      nodes/NODE.key          its public half
      authorized_nodes/NODE.key   the public keys the hub admits; delete one to revoke that node

every file 0600. Security is on whenever the hub is given `keys_dir`: the ROUTER becomes a CURVE server, the
`NodeAuthenticator` answers ZAP requests with the keys in authorized_nodes/ (re-read when that folder changes,
so adding or revoking a node needs no restart), and a refused handshake never reaches ingest, so its packets never
reach fusion. Refusals are logged (rate-limited) and counted by reason. Each admitted connection carries its
CURVE public key as the message property "User-Id"; ingest binds a sensor id to the key that first said HELLO
with it, so one node cannot speak for another's sensor.

HTTP (`ApiGuard`, an ASGI middleware): every state-changing request (any method but GET, HEAD, OPTIONS) needs
`Authorization: Bearer <token>`; reads under /api/ and the WebSocket need it too when `protect_reads` is set
(a browser's WebSocket sends it as the `token` query parameter, since it cannot set headers). Without a token
configured, state changes are allowed only while the hub listens on loopback.
"""

from __future__ import annotations

import collections
import contextlib
import hmac
import ipaddress
import logging
import os
import re
import shutil
import stat
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import zmq
import zmq.asyncio
import zmq.auth
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send
from zmq.auth.asyncio import AsyncioAuthenticator
from zmq.utils import z85
from zmq.utils.monitor import parse_monitor_message

from shared.errors import ConfigError

log = logging.getLogger(__name__)

HUB_KEY_NAME = "hub"
NODES_DIR = "nodes"
AUTHORIZED_DIR = "authorized_nodes"
PUBLIC_SUFFIX = ".key"
SECRET_SUFFIX = ".key_secret"
#: node names become file names: letters, digits, dot, dash, underscore
NODE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")  # fullmatch: "$" also matches before a final "\n"
DIR_MODE = 0o700
FILE_MODE = 0o600
ZAP_DOMAIN = "mocap"
REFUSAL_WARNING_PERIOD_NS = 5_000_000_000
#: ZeroMQ's handshake failures, as the ROUTER's monitor reports them
_HANDSHAKE_FAILED = (
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_AUTH
)
#: HTTP methods that only read
READ_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


# --- key files ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KeyFiles:
    """What `create_keys` wrote (paths), for the operator's instructions."""

    keys_dir: Path
    hub_public: Path
    hub_secret: Path
    node_secrets: dict[str, Path]
    authorized: dict[str, Path]


def _private_dir(path: Path) -> None:
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{path}: exists and is not a folder")
    path.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)
    os.chmod(path, DIR_MODE)  # mkdir's mode is filtered by the umask, and an existing folder keeps its own


def _create_pair(directory: Path, name: str) -> tuple[Path, Path]:
    # The umask makes the files private from their first byte; chmod afterwards in case the library changes.
    old_umask = os.umask(0o077)
    try:
        public, secret = zmq.auth.create_certificates(directory, name)
    finally:
        os.umask(old_umask)
    for path in (public, secret):
        os.chmod(path, FILE_MODE)
    return Path(public), Path(secret)


def create_keys(keys_dir: str | Path, nodes: list[str] | tuple[str, ...] = (), *, overwrite: bool = False) -> KeyFiles:
    """Create the hub's key pair (kept if it exists, unless overwrite) and a key pair per node name, authorised.

    A node whose key files exist is an error unless overwrite (which revokes its old key). ConfigError on a bad name.
    """
    if not zmq.has("curve"):
        raise ConfigError("this libzmq was built without CURVE support; keys would be useless")
    bad = [n for n in nodes if not NODE_NAME.fullmatch(n) or n == HUB_KEY_NAME]
    if bad:
        raise ConfigError(f"node names {bad}: use letters, digits, '.', '-', '_' (not {HUB_KEY_NAME!r})")
    root = Path(keys_dir)
    nodes_dir, authorized_dir = root / NODES_DIR, root / AUTHORIZED_DIR
    for directory in (root, nodes_dir, authorized_dir):
        _private_dir(directory)
    hub_public, hub_secret = root / f"{HUB_KEY_NAME}{PUBLIC_SUFFIX}", root / f"{HUB_KEY_NAME}{SECRET_SUFFIX}"
    if overwrite or not hub_secret.is_file():
        hub_public, hub_secret = _create_pair(root, HUB_KEY_NAME)
        log.info("hub key pair written to %s", hub_secret)
    else:
        HubKeys.load(root)  # the hub's key kept: it must be one the hub can use (ConfigError names the problem)
    existing = [n for n in nodes if (nodes_dir / f"{n}{SECRET_SUFFIX}").exists()]
    if existing and not overwrite:
        raise ConfigError(f"keys for nodes {existing} exist in {nodes_dir}; use --force to replace them")
    node_secrets: dict[str, Path] = {}
    authorized: dict[str, Path] = {}
    for name in nodes:
        public, secret = _create_pair(nodes_dir, name)
        allowed = authorized_dir / public.name
        shutil.copyfile(public, allowed)
        os.chmod(allowed, FILE_MODE)
        node_secrets[name], authorized[name] = secret, allowed
    return KeyFiles(root, hub_public, hub_secret, node_secrets, authorized)


def _check_private(path: Path) -> None:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"{path} is readable by others (mode {stat.S_IMODE(mode):o}); chmod 600 it")


@dataclass(frozen=True)
class HubKeys:
    """The hub's CURVE key pair and where the authorised node keys are."""

    public: bytes
    secret: bytes
    authorized_dir: Path

    @classmethod
    def load(cls, keys_dir: str | Path) -> HubKeys:
        """Read keys_dir (as written by create_keys); ConfigError saying what is missing or too open."""
        root = Path(keys_dir)
        secret_file = root / f"{HUB_KEY_NAME}{SECRET_SUFFIX}"
        authorized_dir = root / AUTHORIZED_DIR
        if not zmq.has("curve"):
            raise ConfigError("keys_dir is set but this libzmq was built without CURVE support")
        if not secret_file.is_file():
            raise ConfigError(f"keys_dir {root}: no {secret_file.name}; create it with `mocap-hub keys {root}`")
        if not authorized_dir.is_dir():
            raise ConfigError(f"keys_dir {root}: no {AUTHORIZED_DIR}/ folder of node public keys")
        _check_private(secret_file)
        try:
            public, secret = zmq.auth.load_certificate(secret_file)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"keys_dir {root}: {secret_file.name}: {exc}") from None
        if secret is None:
            raise ConfigError(f"keys_dir {root}: {secret_file.name} holds no secret key")
        return cls(public, secret, authorized_dir)


def authorised_keys(directory: Path) -> dict[bytes, str]:
    """z85 public key -> node name (the file's stem) for every *.key file in directory; unreadable files skipped."""
    keys: dict[bytes, str] = {}
    for path in sorted(directory.glob(f"*{PUBLIC_SUFFIX}")):
        try:
            public, _ = zmq.auth.load_certificate(path)
        except (OSError, ValueError) as exc:
            log.warning("authorised key %s not usable: %s", path, exc)
            continue
        keys[public] = path.stem  # load_certificate gives the z85 text, as ZAP hands it to callback()
    return keys


def _read_or_error(path: Path) -> bytes | str:
    """The file's bytes, or the error reading it (one unreadable key file, say root's after `sudo mocap-hub keys`
    added a node, must not drop every other key: authorised_keys skips it with a warning)."""
    try:
        return path.read_bytes()
    except OSError as exc:
        return f"{type(exc).__name__}: {exc}"


# --- the ZAP handler ------------------------------------------------------------------------------------------------
RefusalHook = Callable[[str], None]
"""(reason): one refused connection; reasons "unauthorised_key" (ZAP) or "handshake" (any other failure)."""


class NodeAuthenticator(AsyncioAuthenticator):
    """ZAP for the ingest ROUTER: CURVE clients whose public key is in the authorised folder, nothing else.

    The folder is re-read when its modification time changes. Every refusal is counted (`refused`), logged at
    most every 5 s with the peer's address and key, and reported to `on_refused`.
    """

    def __init__(self, context: zmq.asyncio.Context, authorized_dir: Path, on_refused: RefusalHook | None = None,
                 now_ns: Callable[[], int] = time.monotonic_ns) -> None:
        super().__init__(context, log=logging.getLogger(__name__ + ".zap"))
        self.authorized_dir = authorized_dir
        self.refused: collections.Counter[str] = collections.Counter()
        self.admitted = 0
        self._on_refused = on_refused
        self._now_ns = now_ns
        self._keys: dict[bytes, str] = {}
        self._keys_signature: Any = None  # the key files as they were when the keys were read (keys())
        self._peer = ("", b"")
        self._warned_at: int | None = None
        self.configure_curve_callback(domain=ZAP_DOMAIN, credentials_provider=self)

    # zmq.auth's credentials provider interface
    def callback(self, domain: str, key: bytes) -> bool:
        return key in self.keys()

    def keys(self) -> dict[bytes, str]:
        """The authorised keys (z85 -> node name), re-read if the folder or a key file in it changed."""
        # The files themselves, not only the folder's time: a key file rewritten in place (`mocap-hub keys
        # --force`, an editor, cp over it) leaves the folder as it was, and a rewrite within the file system's
        # timestamp granularity keeps even the file's time. A few hundred bytes a key, on handshakes and new HELLOs.
        try:
            files = sorted(self.authorized_dir.glob(f"*{PUBLIC_SUFFIX}"))
        except OSError:  # the folder itself unreadable: no key is known
            files = None
        signature: Any = None if files is None else tuple((p.name, _read_or_error(p)) for p in files)
        if signature != self._keys_signature or signature is None:
            self._keys = authorised_keys(self.authorized_dir) if signature is not None else {}
            self._keys_signature = signature
        return self._keys

    def node_name(self, user_id: str | None) -> str | None:
        """The authorised node name of a connection's User-Id (its z85 public key)."""
        return None if user_id is None else self._keys.get(user_id.encode())

    async def handle_zap_message(self, msg: list[bytes]) -> None:
        # Remember who is asking, for the refusal's log line (the base class replies through _send_zap_reply).
        address = msg[3].decode("utf-8", "replace") if len(msg) > 3 else "?"
        key = z85.encode(msg[6]) if len(msg) > 6 and len(msg[6]) == 32 else b""
        self._peer = (address, key)
        await super().handle_zap_message(msg)

    def _send_zap_reply(self, request_id: bytes, status_code: bytes, status_text: bytes,
                        user_id: str = "anonymous") -> None:
        super()._send_zap_reply(request_id, status_code, status_text, user_id)
        if status_code == b"200":
            self.admitted += 1
            return
        self.refused["unauthorised_key"] += 1
        if self._on_refused is not None:
            self._on_refused("unauthorised_key")
        now_ns = self._now_ns()
        if self._warned_at is None or now_ns - self._warned_at >= REFUSAL_WARNING_PERIOD_NS:
            self._warned_at = now_ns
            address, key = self._peer
            log.warning("refused a node at %s: %s (public key %s; %d refused so far; muted for 5 s)", address,
                        status_text.decode("utf-8", "replace"), key.decode() or "none",
                        sum(self.refused.values()))


class IngestSecurity:
    """CURVE on the ingest ROUTER, its ZAP handler and a watch on failed handshakes.

    Use: `security.start(ctx)` (inside the running loop), `security.secure(socket)` before the socket binds,
    `await security.run()` as a task (the handshake watch; until cancelled), `security.stop()` at the end.
    """

    def __init__(self, keys: HubKeys, on_refused: RefusalHook | None = None,
                 now_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.keys = keys
        self.handshake_failures = 0
        self._on_refused = on_refused
        self._now_ns = now_ns
        self._authenticator: NodeAuthenticator | None = None
        self._monitor: zmq.asyncio.Socket | None = None
        self._socket: zmq.asyncio.Socket | None = None
        self._warned_at: int | None = None

    def start(self, ctx: zmq.asyncio.Context) -> None:
        self._authenticator = NodeAuthenticator(ctx, self.keys.authorized_dir, self._on_refused, self._now_ns)
        self._authenticator.start()
        count = len(self._authenticator.keys())
        log.info("CURVE on: %d authorised node key(s) in %s", count, self.keys.authorized_dir)
        if count == 0:
            log.warning("CURVE on but no authorised node keys in %s: every node will be refused",
                        self.keys.authorized_dir)

    def secure(self, socket: zmq.asyncio.Socket) -> None:
        """Make `socket` a CURVE server with the hub's keys (before it binds) and watch its handshakes."""
        socket.curve_secretkey = self.keys.secret
        socket.curve_publickey = self.keys.public
        socket.curve_server = True
        socket.zap_domain = ZAP_DOMAIN.encode()
        self._socket = socket
        self._monitor = socket.get_monitor_socket(_HANDSHAKE_FAILED)

    async def run(self) -> None:
        """Count handshakes that failed for other reasons than a refused key (no CURVE, wrong hub key, junk)."""
        if self._monitor is None:
            raise RuntimeError("IngestSecurity.run() before secure()")
        while True:
            event = parse_monitor_message(await self._monitor.recv_multipart())
            if event["event"] & zmq.EVENT_HANDSHAKE_FAILED_AUTH:
                continue  # the ZAP handler counted and logged it, with the key
            self.handshake_failures += 1
            if self._on_refused is not None:
                self._on_refused("handshake")
            now_ns = self._now_ns()
            if self._warned_at is None or now_ns - self._warned_at >= REFUSAL_WARNING_PERIOD_NS:
                self._warned_at = now_ns
                log.warning("refused a connection at %s: handshake failed (%s; is the node using CURVE with "
                            "this hub's public key?); muted for 5 s",
                            event.get("endpoint", b"?").decode("utf-8", "replace"),
                            zmq.Event(event["event"]).name)

    def stop(self) -> None:
        if self._socket is not None and self._monitor is not None:
            with contextlib.suppress(zmq.ZMQError):
                self._socket.disable_monitor()
            self._monitor.close(linger=0)
        self._monitor = self._socket = None
        if self._authenticator is not None:
            self._authenticator.stop()
            self._authenticator = None

    def node_name(self, user_id: str | None) -> str | None:
        return None if self._authenticator is None else self._authenticator.node_name(user_id)

    def may_claim(self, sensor_id: str, user_id: str) -> bool:
        """A sensor id with an authorised key of its own name (authorized_nodes/ID.key, as `mocap-hub keys` names
        them) is that key's alone; any other id may be claimed by any authorised key (a node's key named after its
        host, say)."""
        if self._authenticator is None:
            return True
        own = [key for key, name in self._authenticator.keys().items() if name == sensor_id]
        return not own or user_id.encode() in own

    def stats(self) -> dict[str, Any]:
        authenticator = self._authenticator
        return {
            "curve": True,
            "authorised_keys": 0 if authenticator is None else len(authenticator.keys()),
            "admitted": 0 if authenticator is None else authenticator.admitted,
            "refused": {**({} if authenticator is None else dict(authenticator.refused)),
                        "handshake": self.handshake_failures},
        }


# --- HTTP -----------------------------------------------------------------------------------------------------------
def is_loopback(host: str) -> bool:
    """True for a loopback address or localhost (names other than localhost count as exposed)."""
    if host in ("localhost", "ip6-localhost"):
        return True
    with contextlib.suppress(ValueError):
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    return False


def _endpoint_host(endpoint: str) -> str:
    """The host of tcp://HOST:PORT ("" for ipc:// and inproc://, which never leave the machine)."""
    if not endpoint.startswith("tcp://"):
        return "127.0.0.1"
    return endpoint[len("tcp://"):].rpartition(":")[0]


def warn_posture(*, keys_dir: str | None, zmq_endpoint: str, token: str | None, http_host: str) -> list[str]:
    """Log (and return) a warning for each part of the hub that runs without authentication."""
    warnings: list[str] = []
    if keys_dir is None:
        where = _endpoint_host(zmq_endpoint)
        if is_loopback(where):
            warnings.append(f"ZeroMQ ingest {zmq_endpoint} runs unauthenticated (no keys_dir) on loopback: any "
                            "local process can send sensor frames")
        else:
            warnings.append(f"ZeroMQ ingest {zmq_endpoint} is unauthenticated and NOT on loopback: any host that "
                            "reaches it can send sensor frames; create keys with `mocap-hub keys` and set keys_dir")
    if token is None:
        if is_loopback(http_host):
            warnings.append(f"HTTP API on {http_host} has no token: local processes may change settings "
                            "(set token in the config file or MOCAP_HUB_TOKEN)")
        else:
            warnings.append(f"HTTP API on {http_host} has no token and is not on loopback: state-changing "
                            "requests are refused until a token is set")
    for warning in warnings:
        log.warning("%s", warning)
    return warnings


def _bearer(headers: Iterable[tuple[bytes, bytes]]) -> str | None:
    for name, value in headers:
        if name == b"authorization":
            scheme, _, credentials = value.decode("latin-1").partition(" ")
            if scheme.lower() == "bearer":
                return credentials.strip()
    return None


class ApiGuard:
    """ASGI middleware: bearer token for state changes (and, with protect_reads, for /api/ reads and /ws/).

    token None: state changes are allowed only when `allow_without_token` (the hub listens on loopback);
    otherwise they get 403 saying a token must be configured. A missing or wrong token gets 401.
    """

    def __init__(self, app: ASGIApp, token: str | None, *, protect_reads: bool = False,
                 allow_without_token: bool = True) -> None:
        self.app = app
        self.token = token.encode() if token else None
        self.protect_reads = protect_reads
        self.allow_without_token = allow_without_token
        #: refused requests by reason ("missing", "wrong", "no_token_configured")
        self.refused: collections.Counter[str] = collections.Counter()

    def _needs_token(self, scope: Scope) -> bool:
        path: str = scope.get("path", "")
        if scope["type"] == "websocket":
            return self.protect_reads and path.startswith("/ws/")
        if scope.get("method", "GET") not in READ_METHODS:
            return True
        return self.protect_reads and path.startswith("/api/") and path != "/api/health"

    def _check(self, scope: Scope) -> str | None:
        """None if the request may pass, else the refusal's reason."""
        if self.token is None:
            if scope["type"] == "http" and scope.get("method") not in READ_METHODS and not self.allow_without_token:
                return "no_token_configured"
            return None
        given = _bearer(scope.get("headers", []))
        if given is None and scope["type"] == "websocket":
            given = (parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token") or [None])[0]
        if given is None:
            return "missing"
        return None if hmac.compare_digest(given.encode(), self.token) else "wrong"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket") or not self._needs_token(scope):
            await self.app(scope, receive, send)
            return
        reason = self._check(scope)
        if reason is None:
            await self.app(scope, receive, send)
            return
        self.refused[reason] += 1
        if scope["type"] == "websocket":
            # Closing before accepting makes the server answer the upgrade with HTTP 403.
            await send({"type": "websocket.close", "code": 1008, "reason": "token required"})
            return
        if reason == "no_token_configured":
            response = JSONResponse({"detail": "state-changing requests need a token on a hub that is not on "
                                               "loopback: set token in the config file or MOCAP_HUB_TOKEN"},
                                    status_code=403)
        else:
            response = JSONResponse({"detail": f"bearer token {reason}: send Authorization: Bearer <token>"},
                                    status_code=401, headers={"WWW-Authenticate": 'Bearer realm="mocap-hub"'})
        await response(scope, receive, send)


__all__ = [
    "AUTHORIZED_DIR",
    "NODES_DIR",
    "ApiGuard",
    "HubKeys",
    "IngestSecurity",
    "KeyFiles",
    "NodeAuthenticator",
    "authorised_keys",
    "create_keys",
    "is_loopback",
    "warn_posture",
]
