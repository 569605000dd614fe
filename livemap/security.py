"""Authenticated, encrypted sockets: ZeroMQ CURVE with a ZAP handler (pyzmq's ``zmq.auth``).

Keys are pyzmq certificates (``zmq.auth.create_certificates``): ``ID.key`` holds the public key, ``ID.key_secret``
the pair. ``livemap keys new`` writes them (``new_key_pair``: never over an existing file, the secret 0600).

The edge (``EdgeSecurity``) is the CURVE server on every socket it binds (uploads, deltas, snapshots), with its
secret key; a ZAP handler (pyzmq's ``ThreadAuthenticator``) admits a connection only if the client's public key is
one of the ``ID.key`` files in ``authorized_keys_dir`` (``AuthorizedKeys``, pyzmq's credentials-provider
callback). The callback rather than ``configure_curve(location=...)``: that loads the folder once and has to be
called again after every change; the callback looks at the folder as it is now (re-read when its listing
changes, at most every ``reload_s``), so enrolling a vehicle (copying its ``.key`` in) and revoking it (removing
the file) need no restart.

A vehicle's id is its key's: the file name of its public key in that folder. ZAP gives every message the
client's public key as its ``User-Id`` (``zmq.Frame.get("User-Id")``, z85); the edge maps it to the vehicle id
through the same table at every message (``AuthorizedKeys.vehicle_id``), so a removed or replaced key stops
working for connections already open too, and a message that claims another vehicle's id is refused.

Keys never reach a log: errors name the file, never its content, and pyzmq's authenticator (which logs public
keys at debug level) logs through ``livemap.zap`` at INFO at most.
"""

from __future__ import annotations

import logging
import os
import stat
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
import zmq.utils.z85
from zmq.auth.thread import ThreadAuthenticator

from livemap.limits import is_vehicle_id

log = logging.getLogger("livemap.security")

ZAP_DOMAIN = "livemap"
ROLES = ("edge", "vehicle")
PUBLIC_SUFFIX, SECRET_SUFFIX = ".key", ".key_secret"  # pyzmq's (and czmq's) certificate names
DEFAULT_RELOAD_S = 1.0
Z85_KEY_CHARS = 40


class SecurityError(ValueError):
    """A key file is missing, unreadable or not a key; the message names the file (never the key)."""


# ------------------------------------------------------------------------------------------ key files


def new_key_pair(role: str, key_id: str, out_dir: Path | str) -> tuple[Path, Path]:
    """Write ``OUT/ID.key`` (public, 0644) and ``OUT/ID.key_secret`` (the pair, 0600) with
    ``zmq.auth.create_certificates``; refuses to replace either file. Returns their paths."""
    if role not in ROLES:
        raise SecurityError(f"--role must be one of {', '.join(ROLES)} (got {role!r})")
    if not is_vehicle_id(key_id):  # a vehicle's id is its key's file name; the edge's follows the same rule
        raise SecurityError(f"--id {key_id!r}: letters, digits and _.:- only, at most 64")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SecurityError(f"{out}: cannot create the folder ({exc.strerror})") from None
    targets = (out / f"{key_id}{PUBLIC_SUFFIX}", out / f"{key_id}{SECRET_SUFFIX}")
    for target in targets:
        if os.path.lexists(target):
            raise SecurityError(f"{target}: exists; not overwritten (remove it first to make a new key)")
    try:
        # Written in a private folder beside the targets, then hard-linked in: a link never replaces a file, so
        # a file that appeared meanwhile is not overwritten either, and the secret is never readable by others.
        staging = Path(tempfile.mkdtemp(prefix=".keys-", dir=out))
    except OSError as exc:
        raise SecurityError(f"{out}: cannot write there ({exc.strerror})") from None
    linked: list[Path] = []
    try:
        public, secret = (Path(p) for p in zmq.auth.create_certificates(staging, key_id, metadata={"role": role}))
        os.chmod(secret, 0o600)
        os.chmod(public, 0o644)
        for source, target in zip((public, secret), targets):
            os.link(source, target)
            linked.append(target)
    except FileExistsError as exc:
        for target in linked:
            target.unlink()
        raise SecurityError(f"{exc.filename2 or exc.filename}: exists; not overwritten") from None
    except OSError as exc:
        for target in linked:
            target.unlink()
        raise SecurityError(f"{out}: cannot write the key files ({exc.strerror})") from None
    finally:
        for leftover in staging.iterdir():
            leftover.unlink()
        staging.rmdir()
    return targets


def _read_certificate(path: Path, what: str) -> tuple[bytes, bytes | None]:
    try:
        public, secret = zmq.auth.load_certificate(path)
    except FileNotFoundError:
        raise SecurityError(f"{what}: {path}: not found") from None
    except PermissionError:
        raise SecurityError(f"{what}: {path}: not readable (permission denied)") from None
    except (OSError, ValueError) as exc:  # pyzmq says "Invalid certificate file" for a missing file too
        if not path.exists():
            raise SecurityError(f"{what}: {path}: not found") from None
        if path.is_dir():
            raise SecurityError(f"{what}: {path}: is a folder, not a key file") from None
        raise SecurityError(f"{what}: {path}: not a key file ({type(exc).__name__})") from None
    if not _is_z85_key(public) or (secret is not None and not _is_z85_key(secret)):
        raise SecurityError(f"{what}: {path}: not a CURVE key (a key is {Z85_KEY_CHARS} z85 characters)")
    return public, secret


def _is_z85_key(key: bytes) -> bool:
    if len(key) != Z85_KEY_CHARS:
        return False
    try:
        zmq.utils.z85.decode(key)
    except (ValueError, KeyError, TypeError):
        return False
    return True


def load_public_key(path: Path | str, what: str) -> bytes:
    """The z85 public key of a certificate (``ID.key`` or ``ID.key_secret``); ``what`` names the setting."""
    return _read_certificate(Path(path), what)[0]


@dataclass(frozen=True)
class KeyPair:
    public: bytes  # z85
    secret: bytes  # z85

    def __repr__(self) -> str:  # never the secret, also not in a traceback's locals
        return "KeyPair(<z85 public key>, <secret>)"


def load_key_pair(path: Path | str, what: str) -> KeyPair:
    """The pair in an ``ID.key_secret`` file. Refuses a secret that other users can read (as ssh does)."""
    path = Path(path)
    public, secret = _read_certificate(path, what)
    if secret is None:
        raise SecurityError(f"{what}: {path}: holds no secret key (that is the public .key; use the "
                            f"{SECRET_SUFFIX} file)")
    mode = path.stat().st_mode
    if mode & (stat.S_IROTH | stat.S_IWOTH):
        raise SecurityError(f"{what}: {path}: readable or writable by other users (mode {stat.filemode(mode)}); "
                            f"chmod 600 it")
    return KeyPair(public, secret)


# ------------------------------------------------------------------------------------------ enrolled keys


class AuthorizedKeys:
    """The enrolled clients: ``ID.key`` files in one folder, public key -> id. Re-read when the folder's listing
    (names, sizes, modification times) changed, looked at most every ``reload_s``. Thread-safe: the ZAP thread
    asks at each handshake, the daemon's loop at each message.

    ``callback`` is pyzmq's credentials-provider interface (``Authenticator.configure_curve_callback``)."""

    def __init__(self, folder: Path | str, reload_s: float = DEFAULT_RELOAD_S, clock=time.monotonic):
        self.folder = Path(folder)
        self.reload_s = reload_s
        self._clock = clock
        self._lock = threading.Lock()
        self._ids: dict[bytes, str] = {}
        self._signature: tuple | None = None
        self._next_check_s = -float("inf")
        self.refused = 0  # handshakes with a key not enrolled
        self.revocations = 0  # re-reads that removed or replaced a key (whichever thread made them)
        self.admitted = 0
        self.skipped: dict[str, str] = {}  # file name -> why it is not enrolled (logged once per change)
        if not self.folder.is_dir():
            raise SecurityError(f"security.authorized_keys_dir: {self.folder}: "
                                + ("not a folder" if self.folder.exists() else "not found"))
        if not os.access(self.folder, os.R_OK | os.X_OK):
            raise SecurityError(f"security.authorized_keys_dir: {self.folder}: not readable (permission denied)")
        self.refresh(force=True)

    def _listing(self) -> tuple:
        try:
            entries = sorted((e.name, e.stat().st_size, e.stat().st_mtime_ns) for e in os.scandir(self.folder)
                             if e.name.endswith(PUBLIC_SUFFIX))
        except OSError as exc:
            return (("<unreadable>", exc.errno),)
        return tuple(entries)

    def refresh(self, force: bool = False) -> tuple[set[str], set[str]]:
        """Re-read the folder if it is time and it changed: the ids (added, removed); a replaced key counts as
        both."""
        now = self._clock()
        with self._lock:
            if not force and now < self._next_check_s:
                return set(), set()
            self._next_check_s = now + self.reload_s
            listing = self._listing()
            if listing == self._signature:
                return set(), set()
            first, self._signature = self._signature is None, listing
            old = self._ids
            self._ids = self._load()
            added = {vid for key, vid in self._ids.items() if old.get(key) != vid}
            removed = {vid for key, vid in old.items() if self._ids.get(key) != vid}
            self.revocations += bool(removed)
        if added or removed or first:
            log.info("enrolled keys in %s: %d%s%s", self.folder, len(self._ids),
                     f", added {', '.join(sorted(added))}" if added and not first else "",
                     f", removed {', '.join(sorted(removed))}" if removed else "")
        return added, removed

    def _load(self) -> dict[bytes, str]:
        ids: dict[bytes, str] = {}
        skipped: dict[str, str] = {}
        names_of: dict[bytes, list[str]] = {}
        try:
            paths = sorted(self.folder.glob(f"*{PUBLIC_SUFFIX}"))
        except OSError as exc:
            log.warning("cannot list %s (%s): no key enrolled until it can be read", self.folder, exc.strerror)
            return {}
        for path in paths:
            vid = path.name[: -len(PUBLIC_SUFFIX)]
            if not is_vehicle_id(vid):
                skipped[path.name] = "the name is not a vehicle id (letters, digits, _.:-; at most 64)"
                continue
            try:
                key = _read_certificate(path, "security.authorized_keys_dir")[0]
            except SecurityError as exc:
                skipped[path.name] = str(exc).split(": ", 2)[-1]
                continue
            names_of.setdefault(key, []).append(vid)
        for key, vids in names_of.items():
            if len(vids) > 1:  # one key under two names: which vehicle would it be?
                for vid in vids:
                    skipped[vid + PUBLIC_SUFFIX] = f"the same key as {', '.join(v for v in vids if v != vid)}"
                continue
            ids[key] = vids[0]
        for name, why in skipped.items():
            if self.skipped.get(name) != why:
                log.warning("%s/%s not enrolled: %s", self.folder, name, why)
        self.skipped = skipped
        return ids

    def vehicle_id(self, z85_public_key: str | bytes | None) -> str | None:
        """The id enrolled under this key now, or None."""
        if z85_public_key is None:
            return None
        key = z85_public_key.encode("ascii", "replace") if isinstance(z85_public_key, str) else z85_public_key
        return self._ids.get(key)

    @property
    def enrolled(self) -> int:
        return len(self._ids)

    def callback(self, domain: str, z85_public_key: bytes) -> bool:
        """ZAP: admit this handshake? (pyzmq's credentials provider; runs in the authenticator's thread.) An
        unknown key has the folder listed again at once: a key copied in a moment ago is admitted (ZeroMQ does not
        retry a refused handshake by itself). Listing a small folder costs less than the handshake did."""
        self.refresh()
        if self._ids.get(z85_public_key) is None:
            self.refresh(force=True)
        if self._ids.get(z85_public_key) is None:
            self.refused += 1
            return False
        self.admitted += 1
        return True


# ------------------------------------------------------------------------------------------ the two ends


class EdgeSecurity:
    """The edge's CURVE server side: its key pair, the enrolled keys, the ZAP handler on the daemon's context."""

    def __init__(self, server_secret_key: Path | str, authorized_keys_dir: Path | str,
                 reload_s: float = DEFAULT_RELOAD_S):
        self.keys = load_key_pair(server_secret_key, "security.server_secret_key")
        self.authorized = AuthorizedKeys(authorized_keys_dir, reload_s)
        self._auth: ThreadAuthenticator | None = None
        self.messages_refused = 0  # messages on an open connection whose key is no longer enrolled

    @classmethod
    def from_config(cls, security) -> EdgeSecurity | None:
        """None when ``security.curve`` is off (``livemap.config.EdgeSecurityConfig``)."""
        if not security.curve:
            return None
        return cls(security.server_secret_key, security.authorized_keys_dir, security.reload_s)

    def start(self, ctx: zmq.Context) -> None:
        """The ZAP handler, before any socket binds (a handshake without one is not checked)."""
        zap_log = logging.getLogger("livemap.zap")  # pyzmq logs client keys at DEBUG: never shown
        zap_log.setLevel(max(logging.INFO, zap_log.getEffectiveLevel()))
        self._auth = ThreadAuthenticator(ctx, log=zap_log)
        self._auth.start()
        self._auth.configure_curve_callback(ZAP_DOMAIN, credentials_provider=self.authorized)

    def server(self, sock: zmq.Socket) -> None:
        """Make ``sock`` (before it binds) a CURVE server under the ZAP domain."""
        sock.curve_server = True
        sock.curve_publickey = self.keys.public
        sock.curve_secretkey = self.keys.secret
        sock.zap_domain = ZAP_DOMAIN.encode()

    def sender(self, frame: zmq.Frame) -> str | None:
        """The enrolled id of the client that sent this message (any of its frames), or None: its key was
        removed since it connected (counted)."""
        try:
            key = frame.get("User-Id")
        except zmq.ZMQError:
            key = None
        vid = self.authorized.vehicle_id(key)
        if vid is None:
            self.messages_refused += 1
        return vid

    def as_dict(self) -> dict:
        return {"curve": True, "enrolled": self.authorized.enrolled, "handshakes_admitted": self.authorized.admitted,
                "handshakes_refused": self.authorized.refused, "messages_refused": self.messages_refused}

    def stop(self) -> None:
        if self._auth is not None:
            self._auth.stop()
            self._auth = None


@dataclass(frozen=True)
class ClientKeys:
    """A client's key pair and the edge's public key."""

    pair: KeyPair
    server_public: bytes

    @classmethod
    def load(cls, secret_key: Path | str, server_public_key: Path | str, prefix: str = "security") -> ClientKeys:
        return cls(load_key_pair(secret_key, f"{prefix}.secret_key"),
                   load_public_key(server_public_key, f"{prefix}.server_public_key"))

    @classmethod
    def from_config(cls, security) -> ClientKeys | None:
        """None when ``security.curve`` is off (``livemap.config.VehicleSecurityConfig``)."""
        if not security.curve:
            return None
        return cls.load(security.secret_key, security.server_public_key)

    def client(self, sock: zmq.Socket) -> None:
        """Make ``sock`` (before it connects) a CURVE client of the edge."""
        sock.curve_serverkey = self.server_public
        sock.curve_publickey = self.pair.public
        sock.curve_secretkey = self.pair.secret

    def __repr__(self) -> str:
        return "ClientKeys(<keys>)"


def curve_client(sock: zmq.Socket, keys: ClientKeys | None) -> None:
    """``keys.client(sock)``, or nothing without CURVE: one call at every client socket."""
    if keys is not None:
        keys.client(sock)


class KeySet:
    """Keys for a run on one machine (``livemap demo --curve``, the benchmark, the tests): an edge pair and an
    enrolled folder in ``root``, client pairs made on demand, enrolled or not. Real files, as deployed."""

    def __init__(self, root: Path | str, reload_s: float = DEFAULT_RELOAD_S):
        self.root = Path(root)
        self.reload_s = reload_s
        self.edge_public, self.edge_secret = new_key_pair("edge", "edge", self.root / "edge")
        self.enrolled = self.root / "enrolled"
        self.enrolled.mkdir()
        self.pairs: dict[str, tuple[Path, Path]] = {}

    def pair(self, name: str, enrol: bool = True) -> tuple[Path, Path]:
        """``name``'s (public, secret) files, made the first time; copied into the enrolled folder if ``enrol``."""
        if name not in self.pairs:
            self.pairs[name] = new_key_pair("vehicle", name, self.root / "clients")
        if enrol and not (self.enrolled / f"{name}{PUBLIC_SUFFIX}").exists():
            (self.enrolled / f"{name}{PUBLIC_SUFFIX}").write_bytes(self.pairs[name][0].read_bytes())
        return self.pairs[name]

    def client(self, name: str, enrol: bool = True) -> ClientKeys:
        return ClientKeys.load(self.pair(name, enrol)[1], self.edge_public)

    def edge_section(self) -> dict:
        """The edge configuration's ``security`` section."""
        return {"curve": True, "server_secret_key": str(self.edge_secret), "authorized_keys_dir": str(self.enrolled),
                "reload_s": self.reload_s}

    def vehicle_section(self, name: str) -> dict:
        """A vehicle configuration's ``security`` section, its key enrolled."""
        return {"curve": True, "secret_key": str(self.pair(name)[1]), "server_public_key": str(self.edge_public)}
