"""CURVE keys and the enrolled-key table (``livemap.security``), in process: ``livemap keys new``'s files and
modes, the refusal to overwrite, the folder of enrolled keys followed without a restart, the ZAP handler on real
sockets (an enrolled key's messages carry its id, an unenrolled key never connects), bad key files named."""

from __future__ import annotations

import shutil
import stat
from pathlib import Path

import pytest
import zmq
import zmq.auth

from livemap.config import ConfigError, EdgeConfig, VehicleConfig, validate_config
from livemap.security import AuthorizedKeys, ClientKeys, EdgeSecurity, SecurityError, load_key_pair, new_key_pair
from tools import cli

WAIT_MS = 5000


def keys(folder: Path, *ids: str, role: str = "vehicle") -> dict[str, tuple[Path, Path]]:
    return {i: new_key_pair(role, i, folder) for i in ids}


def enrol(folder: Path, made: dict[str, tuple[Path, Path]], *ids: str) -> Path:
    folder.mkdir(exist_ok=True)
    for i in ids:
        shutil.copy(made[i][0], folder / f"{i}.key")
    return folder


def public_of(path: Path) -> bytes:
    return zmq.auth.load_certificate(path)[0]


# ------------------------------------------------------------------------------------------ livemap keys new


def test_keys_new_writes_pyzmq_certificates_with_a_0600_secret(tmp_path, capsys):
    out = tmp_path / "keys"
    assert cli.main(["keys", "new", "--role", "vehicle", "--id", "cav_0", "--out", str(out)]) == 0
    public, secret = out / "cav_0.key", out / "cav_0.key_secret"
    assert sorted(p.name for p in out.iterdir()) == ["cav_0.key", "cav_0.key_secret"]  # no staging folder left
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600 and stat.S_IMODE(public.stat().st_mode) == 0o644
    pub, none = zmq.auth.load_certificate(public)
    pub2, sec = zmq.auth.load_certificate(secret)
    assert none is None and pub == pub2 and zmq.curve_public(sec) == pub  # one pair; the .key has no secret
    printed = capsys.readouterr().out
    assert "cav_0.key" in printed and sec.decode() not in printed  # the secret is never printed


def test_keys_new_never_overwrites(tmp_path, capsys):
    out = tmp_path / "keys"
    public, secret = new_key_pair("edge", "edge", out)
    before = (public.read_bytes(), secret.read_bytes())
    assert cli.main(["keys", "new", "--role", "edge", "--id", "edge", "--out", str(out)]) == 2
    assert capsys.readouterr().err == f"livemap: error: {public}: exists; not overwritten (remove it first to make " \
                                      "a new key)\n"
    assert (public.read_bytes(), secret.read_bytes()) == before
    public.unlink()  # only the secret left: still refused, and no public key of another pair appears beside it
    assert cli.main(["keys", "new", "--role", "edge", "--id", "edge", "--out", str(out)]) == 2
    assert "edge.key_secret: exists" in capsys.readouterr().err
    assert not public.exists() and secret.read_bytes() == before[1]


def test_keys_new_refuses_an_id_that_is_not_a_vehicle_id(tmp_path, capsys):
    assert cli.main(["keys", "new", "--role", "vehicle", "--id", "../cav", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err == "livemap: error: --id '../cav': letters, digits and _.:- only, at most 64\n"
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------ key files


def test_bad_key_files_are_named_never_shown(tmp_path):
    made = keys(tmp_path, "cav_0")
    public, secret = made["cav_0"]
    with pytest.raises(SecurityError, match=r"^security.secret_key: .*/absent.key_secret: not found$"):
        load_key_pair(tmp_path / "absent.key_secret", "security.secret_key")
    with pytest.raises(SecurityError, match=r"cav_0.key: holds no secret key \(that is the public .key"):
        load_key_pair(public, "security.secret_key")
    junk = tmp_path / "junk.key_secret"
    junk.write_text("not a certificate\n")
    with pytest.raises(SecurityError, match=r"^k: .*junk.key_secret: not a key file \(ValueError\)$"):
        load_key_pair(junk, "k")
    short = tmp_path / "short.key_secret"
    short.write_text('curve\n    public-key = "abc"\n    secret-key = "def"\n')
    with pytest.raises(SecurityError, match=r"short.key_secret: not a CURVE key \(a key is 40 z85 characters\)$"):
        load_key_pair(short, "k")
    secret.chmod(0o644)
    with pytest.raises(SecurityError, match=r"readable or writable by other users \(mode -rw-r--r--\); chmod 600") \
            as err:
        load_key_pair(secret, "k")
    assert zmq.auth.load_certificate(secret)[1].decode() not in str(err.value)
    secret.chmod(0o600)
    assert repr(load_key_pair(secret, "k")) == "KeyPair(<z85 public key>, <secret>)"


def test_curve_needs_its_keys_named_in_the_configuration():
    with pytest.raises(ConfigError, match=r"^edge.yaml: security: curve: true needs server_secret_key and "
                                          r"authorized_keys_dir$"):
        validate_config(EdgeConfig, {"security": {"curve": True}}, "edge.yaml")
    with pytest.raises(ConfigError, match=r"^v.yaml: security: curve: true needs server_public_key$"):
        validate_config(VehicleConfig, {"vehicle_id": "cav_0", "source": {"type": "trace", "path": "t"},
                                        "security": {"curve": True, "secret_key": "cav_0.key_secret"}}, "v.yaml")
    assert validate_config(EdgeConfig, {}, "edge.yaml").security.curve is False  # plain sockets by default


# ------------------------------------------------------------------------------------------ enrolled keys


def test_enrolled_keys_follow_the_folder_without_a_restart(tmp_path):
    made = keys(tmp_path / "made", "cav_0", "cav_1", "cav_2", "stranger")
    folder = enrol(tmp_path / "enrolled", made, "cav_0", "cav_1")
    (folder / "bad id!.key").write_bytes(made["cav_2"][0].read_bytes())  # not a vehicle id: not enrolled
    (folder / "junk.key").write_text("garbage\n")
    (folder / "cav_2.key_secret").write_bytes(made["cav_2"][1].read_bytes())  # not a .key: ignored
    clock = [0.0]
    enrolled = AuthorizedKeys(folder, reload_s=1.0, clock=lambda: clock[0])
    k0, k1, k2, ks = (public_of(made[i][0]) for i in ("cav_0", "cav_1", "cav_2", "stranger"))
    assert (enrolled.vehicle_id(k0), enrolled.vehicle_id(k1), enrolled.vehicle_id(k2)) == ("cav_0", "cav_1", None)
    assert enrolled.vehicle_id(k0.decode()) == "cav_0"  # zmq.Frame.get("User-Id") gives text
    assert sorted(enrolled.skipped) == ["bad id!.key", "junk.key"]
    assert enrolled.callback("livemap", k0) and not enrolled.callback("livemap", ks)
    assert (enrolled.admitted, enrolled.refused) == (1, 1)

    (folder / "cav_1.key").unlink()  # revoke cav_1, enrol cav_2
    shutil.copy(made["cav_2"][0], folder / "cav_2.key")
    assert enrolled.refresh() == (set(), set())  # not looked at before reload_s
    assert enrolled.vehicle_id(k1) == "cav_1"
    clock[0] = 1.0
    assert enrolled.refresh() == ({"cav_2"}, {"cav_1"})
    assert (enrolled.vehicle_id(k1), enrolled.vehicle_id(k2), enrolled.enrolled) == (None, "cav_2", 2)
    clock[0] = 2.0
    assert enrolled.refresh() == (set(), set())  # unchanged: nothing re-read

    shutil.copy(made["cav_0"][0], folder / "twin.key")  # one key under two names: neither id is trusted
    clock[0] = 3.0
    assert enrolled.refresh() == (set(), {"cav_0"})
    assert enrolled.vehicle_id(k0) is None and enrolled.skipped["twin.key"] == "the same key as cav_0"
    assert enrolled.revocations == 2  # cav_1 removed, cav_0 made ambiguous


def test_a_missing_folder_is_named(tmp_path):
    with pytest.raises(SecurityError, match=r"^security.authorized_keys_dir: .*/nowhere: not found$"):
        AuthorizedKeys(tmp_path / "nowhere")
    (tmp_path / "file").write_text("")
    with pytest.raises(SecurityError, match=r"/file: not a folder$"):
        AuthorizedKeys(tmp_path / "file")


# ------------------------------------------------------------------------------------------ ZAP on real sockets


def test_zap_admits_enrolled_keys_and_gives_each_message_its_id(tmp_path):
    made = keys(tmp_path / "made", "cav_0", "stranger")
    server_public, server_secret = new_key_pair("edge", "edge", tmp_path / "edge")
    folder = enrol(tmp_path / "enrolled", made, "cav_0")
    security = EdgeSecurity(server_secret, folder, reload_s=0.05)
    ctx = zmq.Context()
    try:
        security.start(ctx)
        router = ctx.socket(zmq.ROUTER)
        security.server(router)
        port = router.bind_to_random_port("tcp://127.0.0.1")

        def client(name: str | None) -> zmq.Socket:
            sock = ctx.socket(zmq.DEALER)
            if name is not None:
                ClientKeys.load(made[name][1], server_public).client(sock)
            sock.connect(f"tcp://127.0.0.1:{port}")
            return sock

        good, stranger, plain = client("cav_0"), client("stranger"), client(None)
        for sock in (stranger, plain, good):
            sock.send(b"hello")
        assert router.poll(WAIT_MS)
        frames = router.recv_multipart(copy=False)
        assert frames[1].bytes == b"hello" and security.sender(frames[0]) == "cav_0"
        assert not router.poll(300)  # neither the unenrolled key nor a plain client got through
        assert security.authorized.refused >= 1 and security.authorized.admitted == 1

        (folder / "cav_0.key").unlink()  # revoked: its open connection's next message has no id
        _, removed = security.authorized.refresh(force=True)
        assert removed == {"cav_0"} and security.authorized.revocations == 1  # the daemon rebinds its PUB on this
        good.send(b"again")
        assert router.poll(WAIT_MS)
        assert security.sender(router.recv_multipart(copy=False)[0]) is None
        assert security.as_dict() == {"curve": True, "enrolled": 0, "handshakes_admitted": 1,
                                      "handshakes_refused": security.authorized.refused, "messages_refused": 1}
        for sock in (router, good, stranger, plain):
            sock.close(linger=0)
    finally:
        security.stop()
        ctx.term()
