"""CURVE keys of a deployment: the replay server's key pair and the client keys it admits, and the
password of the deployment's Redis.

ZeroMQ's CURVE (``zmq.auth``) encrypts every connection and authenticates both ends: a client must
know the server's public key, and the server admits only clients whose public key it holds.
``bicnet keys init DIR`` writes, in ZeroMQ's certificate format (one flat directory, so that it can
be a Kubernetes or compose secret as it is):

    DIR/server.key_secret      the replay server's key pair (only the replay server needs it)
    DIR/server.key             its public key (every client needs it)
    DIR/client.key_secret      the clients' key pair (actors, learner, benchmarks)
    DIR/client.key             its public key: every NAME.key but server.key is on the allow-list
    DIR/redis_password         the password of the deployment's Redis (compose and Kubernetes)

Another client of its own: ``bicnet keys add DIR NAME`` writes ``DIR/NAME.key_secret`` and
``DIR/NAME.key`` (admitted from the replay server's next start). Secret files are readable by their
owner only. ``bicnet up`` makes a directory per run in its run dir.
"""

from __future__ import annotations

import logging
import secrets
import threading
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from zmq.utils import z85

log = logging.getLogger("bicnet.keys")

SERVER, CLIENT, REDIS_PASSWORD = "server", "client", "redis_password"
ZAP_ENDPOINT = "inproc://zeromq.zap.01"  # where libzmq asks a process whether to admit a peer (RFC 27)


class KeyFileError(ValueError):
    """A key directory that cannot be used (missing, incomplete, unreadable): the message says what."""


@dataclass(frozen=True)
class ServerKeys:
    public: bytes  # Z85, 40 bytes
    secret: bytes
    allowed: frozenset[bytes]  # binary public keys (32 bytes each) of the admitted clients


@dataclass(frozen=True)
class ClientKeys:
    public: bytes
    secret: bytes
    server: bytes  # the server's public key

    def apply(self, socket: zmq.Socket) -> None:
        """Make ``socket`` a CURVE client of the server (before it connects)."""
        socket.curve_secretkey, socket.curve_publickey, socket.curve_serverkey = self.secret, self.public, self.server


def init_keys(directory: str | Path, *, exist_ok: bool = False) -> Path:
    """A new server key pair, the clients' key pair and a Redis password; refuses to overwrite keys
    (``exist_ok``: leaves a complete directory as it is, so that a deployment's start can run it)."""
    directory = Path(directory)
    if (directory / f"{SERVER}.key_secret").exists():
        if exist_ok:
            server_keys(directory)  # complete and readable, or an error naming what is wrong
            return directory
        raise KeyFileError(f"{directory} already holds keys (server.key_secret): remove it first to make new ones")
    directory.mkdir(parents=True, exist_ok=True)
    _create(directory, SERVER)
    add_client(directory, CLIENT)
    password = directory / REDIS_PASSWORD
    password.touch(mode=0o600)
    password.write_text(secrets.token_urlsafe(24) + "\n")
    return directory


def run_keys(directory: str | Path) -> Path:
    """The key directory of a run (``bicnet up``): made at its first start, the same on every resume."""
    directory = Path(directory)
    if not (directory / f"{SERVER}.key_secret").exists():
        init_keys(directory)
    return directory


def add_client(directory: str | Path, name: str) -> Path:
    """A key pair for client ``name`` (``DIR/name.key_secret``), its public key on the allow-list."""
    directory = Path(directory)
    if not name.replace("-", "").replace("_", "").isalnum() or name == SERVER:
        raise KeyFileError(f"client name must be letters, digits, - or _ (and not {SERVER!r}), got {name!r}")
    if not (directory / f"{SERVER}.key").exists():
        raise KeyFileError(f"{directory} holds no server key: run `bicnet keys init {directory}` first")
    _create(directory, name)
    return directory / f"{name}.key_secret"


def _create(directory: Path, name: str) -> None:
    public, secret = zmq.auth.create_certificates(str(directory), name)
    Path(secret).chmod(0o600)


def _load(path: Path, *, secret: bool) -> tuple[bytes, bytes | None]:
    try:
        public, private = zmq.auth.load_certificate(str(path))
    except (OSError, ValueError) as err:
        raise KeyFileError(f"cannot read the CURVE key {path}: {err} (`bicnet keys init DIR` writes a key directory)") \
            from None
    if secret and private is None:
        raise KeyFileError(f"{path} holds no secret key")
    return public, private


def server_keys(directory: str | Path) -> ServerKeys:
    directory = Path(directory)
    public, secret = _load(directory / f"{SERVER}.key_secret", secret=True)
    listed = sorted(path for path in directory.glob("*.key") if path.name != f"{SERVER}.key")
    if not listed:
        raise KeyFileError(f"{directory} holds no client key (NAME.key): no client could connect")
    return ServerKeys(public, secret, frozenset(z85.decode(_load(path, secret=False)[0]) for path in listed))


def client_keys(directory: str | Path, name: str = CLIENT) -> ClientKeys:
    directory = Path(directory)
    public, secret = _load(directory / f"{name}.key_secret", secret=True)
    server, _ = _load(directory / f"{SERVER}.key", secret=False)
    return ClientKeys(public, secret, server)


# ---------------------------------------------------------------------------------------- the server side
class Authenticator:
    """The ZAP handler of one ZeroMQ context: admits a CURVE peer of a socket whose ``zap_domain`` is
    registered if its public key is on that domain's allow-list. One per context (libzmq asks
    ``inproc://zeromq.zap.01`` of the socket's context); servers register and unregister domains."""

    _by_context: dict[int, Authenticator] = {}
    _lock = threading.Lock()

    def __init__(self, context: zmq.Context):
        self.context, self.domains, self.refused = context, {}, 0
        self.socket = context.socket(zmq.REP)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.bind(ZAP_ENDPOINT)
        self._thread = threading.Thread(target=self._serve, name="zap-handler", daemon=True)
        self._thread.start()

    @classmethod
    def register(cls, context: zmq.Context, domain: bytes, allowed: frozenset[bytes]) -> Authenticator:
        with cls._lock:
            auth = cls._by_context.get(id(context))
            if auth is None:
                auth = cls._by_context[id(context)] = cls(context)
            auth.domains[domain] = allowed
            return auth

    def unregister(self, domain: bytes) -> None:
        with self._lock:
            self.domains.pop(domain, None)

    def _serve(self) -> None:
        while True:
            try:
                frames = self.socket.recv_multipart()
            except zmq.ZMQError:  # the context is terminating
                return
            version, request_id, domain, address, _identity, mechanism, *credentials = frames
            admitted = mechanism == b"CURVE" and bool(credentials) and credentials[0] in self.domains.get(domain, ())
            if not admitted:
                self.refused += 1
                if self.refused <= 10:
                    log.warning("refused a peer at %s: its CURVE key is not on the allow-list of %s",
                                address.decode(errors="replace"), domain.decode(errors="replace"))
            self.socket.send_multipart([version, request_id, b"200" if admitted else b"400",
                                        b"OK" if admitted else b"key not admitted", b"", b""])


# ------------------------------------------------------------------------------ handshakes, watched
HANDSHAKE_FAILED = (zmq.EVENT_HANDSHAKE_FAILED_AUTH | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
                    | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL)


def watch_handshakes(socket: zmq.Socket) -> zmq.Socket:
    """A monitor of ``socket``'s failed security handshakes (``handshake_failures`` reads it)."""
    return socket.get_monitor_socket(HANDSHAKE_FAILED)


def handshake_failures(monitor: zmq.Socket) -> list[int]:
    """The failed handshakes' event kinds (``zmq.EVENT_HANDSHAKE_FAILED_*``) since the last call."""
    from zmq.utils.monitor import recv_monitor_message

    events = []
    while monitor.poll(0):
        events.append(recv_monitor_message(monitor)["event"])
    return events


# ---------------------------------------------------------------------------------------- the command
def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    init = sub.add_parser("init", help="a new key directory: the server's key pair, a client key pair, a Redis "
                          "password")
    init.add_argument("dir", help="the key directory to create (refused if it holds keys)")
    init.add_argument("--exist-ok", action="store_true", help="leave a complete key directory as it is")
    add = sub.add_parser("add", help="one more client: its key pair in DIR (admitted from the server's next start)")
    add.add_argument("dir", help="a key directory made by `bicnet keys init`")
    add.add_argument("name", help="the client's name (letters, digits, - and _): DIR/NAME.key_secret")


def run(args) -> int:
    if args.action == "init":
        existed = (Path(args.dir) / f"{SERVER}.key_secret").exists()
        directory = init_keys(args.dir, exist_ok=args.exist_ok)
        print(f"bicnet keys: {directory} already holds keys: left as they are" if existed else
              f"bicnet keys: CURVE keys in {directory}: server.key_secret (the replay server's), server.key (its "
              f"public key), client.key_secret (actors' and learners'), redis_password. Give the replay server, the "
              f"actors and the learner --curve-dir {directory} (or BICNET_CURVE_DIR).")
    else:
        path = add_client(args.dir, args.name)
        print(f"bicnet keys: {path} made; the replay server admits it from its next start")
    return 0
