"""Per-installation credentials (zee.credentials) and the authenticated embedded mesh they guard."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from zee import access, bus, credentials
from zee.router import RouterProcess

ROOT = Path(__file__).resolve().parents[1]


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_generated_on_first_use_private_and_stable(tmp_path: Path) -> None:
    env = {credentials.ENV_CONFIG_DIR: str(tmp_path / "cfg")}
    first = credentials.installation(env)
    assert first.dictionary == tmp_path / "cfg" / credentials.CREDENTIALS_FILE
    assert mode(first.dictionary) == 0o600 and mode(first.dictionary.parent) == 0o700
    assert len(first.password) >= 24
    assert credentials.installation(env) == first  # read back, not regenerated
    assert credentials.installation({credentials.ENV_CONFIG_DIR: str(tmp_path / "other")}).password != first.password


def test_config_dir_follows_xdg_then_home(tmp_path: Path) -> None:
    assert credentials.config_dir({"XDG_CONFIG_HOME": str(tmp_path)}) == tmp_path / "zee"
    assert credentials.config_dir({"HOME": str(tmp_path)}) == tmp_path / ".config" / "zee"
    assert credentials.config_dir({credentials.ENV_CONFIG_DIR: "/x", "XDG_CONFIG_HOME": "/y"}) == Path("/x")


@pytest.mark.process
def test_processes_starting_together_share_one_password(tmp_path: Path) -> None:
    code = "from zee import credentials; print(credentials.installation().password)"
    env = {**os.environ, credentials.ENV_CONFIG_DIR: str(tmp_path / "race")}
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
             for _ in range(4)]
    passwords = {p.communicate(timeout=60)[0].strip() for p in procs}
    assert len(passwords) == 1 and all(passwords)


def test_client_config_opens_as_it_is(tmp_path: Path) -> None:
    env = {credentials.ENV_CONFIG_DIR: str(tmp_path)}
    path = credentials.write_client_config(7447, env)
    assert mode(path) == 0o600
    conf = zenoh.Config.from_file(str(path))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    # As the operator role: an outside program may send goals and read, not publish.
    operator = credentials.installation(env, access.OPERATOR)
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == operator.user == "operator"
    assert json.loads(conf.get_json("transport/auth/usrpwd/password")) == operator.password


def test_every_role_has_its_own_password_and_users_are_added_without_changing_others(tmp_path: Path) -> None:
    env = {credentials.ENV_CONFIG_DIR: str(tmp_path)}
    (tmp_path / credentials.CREDENTIALS_FILE).write_text("zee:old-password\n")  # an older installation's file
    assert credentials.installation(env).password == "old-password"  # the owner, kept
    roles = {user: credentials.installation(env, user).password for user in access.ROLES}
    assert len(set(roles.values())) == len(roles)
    credentials.ensure_users(["hal-left"], env)
    assert credentials.installation({**env, credentials.ENV_USER: "hal-left"}).user == "hal-left"
    assert {user: credentials.installation(env, user).password for user in access.ROLES} == roles
    assert mode(tmp_path / credentials.CREDENTIALS_FILE) == 0o600
    with pytest.raises(ValueError, match="no password for user 'hal-right'"):
        credentials.installation(env, "hal-right")  # only `zee up` makes a hand's HAL user
    with pytest.raises(ValueError, match="invalid user name"):
        credentials.ensure_users(["a:b"], env)


@pytest.mark.process
def test_the_embedded_mesh_needs_the_credentials(port: int, zee_config_dir: Path) -> None:
    with bus.open_session(bus.embedded_config(port, seed=True)) as seed:
        with bus.open_session(bus.embedded_config(port, seed=False)) as member:
            assert eventually(lambda: len(member.info.peers_zid()) == 1)
        stranger_conf = bus.peer_config(connect=[bus.loopback(port)])  # what tests and outsiders open by default
        with bus.open_session(stranger_conf) as stranger:
            time.sleep(1.0)
            assert not stranger.info.peers_zid() and not seed.info.peers_zid()
        guessed = zee_config_dir / "guessed.txt"
        guessed.write_text("zee:guess\n")
        wrong = credentials.secure(bus.peer_config(connect=[bus.loopback(port)]),
                                   credentials.Credentials("zee", "guess", guessed))
        with bus.open_session(wrong) as guesser:
            time.sleep(1.0)
            assert not guesser.info.peers_zid()


def eventually(check, timeout: float = 5.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if check():
            return True
        time.sleep(0.02)
    return bool(check())


def test_deployment_secrets_are_generated_once_per_user(tmp_path: Path) -> None:
    env = {"ZEE_PASSWORD_HAL_LEFT": "from-the-environment"}
    users = credentials.acl_users(ROOT / "deploy" / "router-acl.json5")
    assert {"commander", "extractor", "recorder", "operator", "hal-left", "hal-right"} <= set(users)
    dictionary = credentials.write_deployment(tmp_path / "secrets", users, env=env)
    lines = dict(line.split(":", 1) for line in dictionary.read_text().splitlines())
    assert set(lines) == set(users)
    assert lines["hal-left"] == "from-the-environment"
    assert len(set(lines.values())) == len(lines)  # every user its own password
    for user, password in lines.items():
        client = tmp_path / "secrets" / "clients" / f"{user}.json5"
        assert mode(client) == 0o600
        conf = zenoh.Config.from_file(str(client))
        assert json.loads(conf.get_json("transport/auth/usrpwd/password")) == password
    assert mode(dictionary) == 0o600
    before = dictionary.read_text()
    credentials.write_deployment(tmp_path / "secrets", users, env={})
    assert dictionary.read_text() == before  # a restart keeps the passwords


@pytest.mark.process
def test_router_binds_loopback_and_warns_without_auth_elsewhere(tmp_path: Path) -> None:
    from zee import router

    assert (f"tcp/127.0.0.1:{bus.DEFAULT_PORT}",) == router.DEFAULT_LISTEN
    log = tmp_path / "router.log"
    with RouterProcess(bus.free_port(), listen_host="0.0.0.0", log_path=log):
        pass
    assert "without authentication" in log.read_text()
    log2 = tmp_path / "router2.log"
    with RouterProcess(bus.free_port(), log_path=log2):
        pass
    assert "without authentication" not in log2.read_text()


@pytest.mark.process
@pytest.mark.parametrize("user", ["operator"])
def test_deployment_secrets_work_with_the_hardened_router(tmp_path: Path, user: str) -> None:
    secrets_dir = tmp_path / "secrets"
    acl = ROOT / "deploy" / "router-acl.json5"
    assert credentials.main([str(secrets_dir), "--acl", str(acl)]) == 0
    with RouterProcess(bus.free_port(), config=acl, log_path=tmp_path / "router.log",
                       cfg=[("transport/auth/usrpwd/dictionary_file", json.dumps(str(secrets_dir / "credentials.txt")))]
                       ) as r:
        conf = bus.session_config(env={bus.ENV_CONFIG: str(secrets_dir / "clients" / f"{user}.json5"),
                                       bus.ENV_CONNECT: r.endpoint})
        conf.insert_json5("connect/timeout_ms", "5000")
        with zenoh.open(conf) as s:
            assert eventually(lambda: bool(list(s.info.routers_zid())))
