"""Per-robot identities (docs/security.md): key folders, the operator-signed roster, `udon keys`, key-file modes,
and what one robot's key can and cannot sign."""

from __future__ import annotations

import stat
from dataclasses import replace

import pytest
from codec_cases import rejected
from typer.testing import CliRunner

from transport import keys
from transport.codec import Codec, CodecConfig, Keyring, Roster, TeamSeal
from transport.codec.envelope import signed_digest
from transport.codec.identity import (
    OPERATOR_FILE,
    OPERATOR_ID,
    ROSTER_FILE,
    add_agents,
    init_folder,
    load_private_key,
    revoke_agents,
)
from transport.codec.team_key import PREVIOUS_KEY_FILE, open_box, rotate_team_key, team_key_of
from transport.config import TransportConfig
from transport.link import LinkPolicy, LinkTable
from transport.node import Node
from transport.operator import check_update, decode_table
from udon_common.errors import ConfigError
from udon_mesh.cli.main import app

pytestmark = pytest.mark.timeout(60)
TEAM = "idteam"
CFG = CodecConfig(team=TEAM)
ACK = {"target": 2, "epoch": 5, "life": 9, "version": 1, "held": [1]}


def codec(folder, agent: int) -> Codec:
    return Codec(CFG, None, agent, keyring=Keyring.from_folder(folder, TEAM, agent))


def test_a_key_folder_holds_private_files_0600_and_a_signed_roster(tmp_path):
    roster = init_folder(tmp_path, TEAM, [0, 1, 2])
    assert roster.version == 1 and sorted(roster.agents) == [0, 1, 2]
    for name in ("team.key", "operator.key", "agent_0.key", "agent_1.key", "agent_2.key"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o600, name
    assert Roster.load(tmp_path / ROSTER_FILE) == roster
    with pytest.raises(ConfigError, match="exists"):
        init_folder(tmp_path, TEAM, [0])  # never overwritten
    text = (tmp_path / ROSTER_FILE).read_text()
    (tmp_path / ROSTER_FILE).write_text(text.replace(roster.agents[1].hex(), roster.agents[2].hex()))
    with pytest.raises(ConfigError, match="signature does not match"):  # a key swapped by hand
        Roster.load(tmp_path / ROSTER_FILE)


def test_key_files_open_to_group_or_others_are_refused_with_the_fix(tmp_path):
    init_folder(tmp_path, TEAM, [0, 1])
    (tmp_path / "agent_1.key").chmod(0o640)
    with pytest.raises(ConfigError, match=r"mode 0640.*chmod 600"):
        Keyring.from_folder(tmp_path, TEAM, 1)
    (tmp_path / "team.key").chmod(0o604)
    with pytest.raises(ConfigError, match=r"mode 0604.*chmod 600"):
        TransportConfig(team=TEAM, keys=str(tmp_path)).team_key()
    with pytest.raises(ConfigError, match="roster of team 'idteam'"):
        Keyring.from_folder(tmp_path, "other", 0)
    (tmp_path / "agent_0.key").rename(tmp_path / "agent_5.key")  # a robot with another robot's key file
    with pytest.raises(ConfigError, match="id 5 is not listed"):
        Keyring.from_folder(tmp_path, TEAM, 5)


def test_one_robots_key_cannot_speak_for_another_robot_or_the_operator(tmp_path):
    init_folder(tmp_path, TEAM, [0, 1, 2])
    a1, a2 = codec(tmp_path, 1), codec(tmp_path, 2)
    ack = a1.encode_control("ack", ACK, version=1, to=2)
    assert a2.open(ack, sender=1).body == ACK
    rejected("bad_signature", a2.open, ack, sender=0)  # agent 1's message put on a key naming agent 0
    status = a1.encode_control("status", {"round": 1})
    rejected("bad_signature", a2.open, status, sender=OPERATOR_ID)  # ... or naming the operator
    # shared mode (the team key alone) signs with other keys than the roster's: refused
    shared = Codec(CFG, (tmp_path / "team.key").read_bytes().strip(), 1)
    rejected("bad_signature", a2.open, shared.encode_control("status", {"round": 2}), sender=1)
    # a link table counts only when the operator signed it; a robot's own table of version > 0 is refused
    operator = codec(tmp_path, OPERATOR_ID)
    table = LinkTable.from_edges([{"src": 1, "dst": 2, "up": False}], default=LinkPolicy(), version=3)
    signed = operator.encode_control("link_table", {"edges": table.edges()}, version=3)
    assert decode_table(a2, signed, 1, LinkPolicy())[1] is True  # served by agent 1, signed by the operator
    forged = a1.encode_control("link_table", {"edges": table.edges()}, version=4)
    rejected("bad_signature", decode_table, a2, forged, 1, LinkPolicy())
    initial = a1.encode_control("link_table", {"edges": []}, version=0)  # agent 1's agents.toml table
    assert decode_table(a2, initial, 1, LinkPolicy())[1] is False  # informs udon-link, never adopted


def test_a_revoked_robot_is_refused_by_every_reader_of_the_new_roster(tmp_path):
    init_folder(tmp_path, TEAM, [0, 1, 2])
    a1 = codec(tmp_path, 1)
    before = a1.encode_control("status", {"round": 1})
    roster = revoke_agents(tmp_path, [1])
    assert roster.version == 2 and roster.revoked == {1} and 1 not in roster.agents
    a2 = codec(tmp_path, 2)
    rejected("unknown_signer", a2.open, before, sender=1)
    rejected("unknown_signer", a2.open, a1.encode_control("status", {"round": 2}), sender=1)
    with pytest.raises(ConfigError, match="revoked"):
        Keyring.from_folder(tmp_path, TEAM, 1)  # the lost robot's own key no longer starts an agent
    with pytest.raises(ConfigError, match="never reused"):
        add_agents(tmp_path, [1])
    assert add_agents(tmp_path, [3]).version == 3
    assert codec(tmp_path, 2).open(codec(tmp_path, 3).encode_control("status", {"round": 1}), sender=3).sender == 3
    rejected("unknown_signer", a2.open, b"x" * 100, sender=7)  # never listed


def test_udon_keys_cli(tmp_path):
    runner = CliRunner()
    out = tmp_path / "keys"
    res = runner.invoke(app, ["keys", "init", "--agents", "2", "--out", str(out), "--team", TEAM])
    assert res.exit_code == 0, res.output
    assert "roster version 1" in res.output and "agent_1.key" in res.output
    res = runner.invoke(app, ["keys", "add", "--dir", str(out), "--agent", "5"])
    assert res.exit_code == 0 and "roster version 2" in res.output, res.output
    res = runner.invoke(app, ["keys", "revoke", "--dir", str(out), "--agent", "0"])
    assert res.exit_code == 0 and "revoked [0]" in res.output, res.output
    res = runner.invoke(app, ["keys", "show", "--dir", str(out)])
    assert res.exit_code == 0 and "robots [1, 5]" in res.output, res.output
    res = runner.invoke(app, ["keys", "revoke", "--dir", str(out), "--agent", "9"])
    assert res.exit_code == 2 and "not listed" in res.output and "Traceback" not in res.output
    res = runner.invoke(app, ["keys", "init", "--agents", "2", "--out", str(out)])
    assert res.exit_code == 2 and "exists" in res.output
    # the folder is what transport.keys names: agent 5 signs, agent 1 verifies
    t = TransportConfig(team=TEAM, keys=str(out))
    five = Codec(CFG, None, 5, keyring=t.keyring(5))
    assert Codec(CFG, None, 1, keyring=t.keyring(1)).open(five.encode_control("status", {"round": 1}), sender=5)
    reader = t.keyring(OPERATOR_ID, sign=False)  # udon-collect: verifies without a private key
    assert reader.knows(5) and not reader.knows(0) and not reader.can_sign
    assert keys.OPERATOR_ID == OPERATOR_ID


def test_a_replayed_operator_table_is_ignored_after_a_restart(tmp_path):
    """The daemon checkpoints Node.policy_frame (the operator's signed table) and hands it to the next Node: a table
    captured earlier and replayed after the restart is older, so it is ignored (status ``ignored``)."""
    init_folder(tmp_path, TEAM, [0, 1])
    operator = codec(tmp_path, OPERATOR_ID)
    tables = {
        v: operator.encode_control("link_table", {"edges": [{"src": 0, "dst": 1, "success": v / 10}]}, version=v)
        for v in (3, 5)
    }
    cfg = TransportConfig(team=TEAM, keys=str(tmp_path))
    before = Node(cfg, 1, codec(tmp_path, 1))
    before._on_table(tables[5], OPERATOR_ID)  # what udon-link published last
    assert before.table.version == 5 and before.policy_frame == tables[5]
    after = Node(cfg, 1, codec(tmp_path, 1), policy_frame=before.policy_frame)  # restarted from its checkpoint
    assert after.table.version == 5
    after._on_table(tables[3], OPERATOR_ID)  # the captured older table, replayed
    after._on_table(tables[5], OPERATOR_ID)  # the same one again
    assert after.table.version == 5 and after.ignored.as_dict() == {str(OPERATOR_ID): {"replay": 1, "stale": 1}}
    fresh = Node(cfg, 1, codec(tmp_path, 1))  # without a checkpoint the replay would be adopted
    fresh._on_table(tables[3], OPERATOR_ID)
    assert fresh.table.version == 3


def test_a_roster_update_replaces_the_keys_only_when_the_operator_signed_a_successor(tmp_path):
    init_folder(tmp_path, TEAM, [0, 1, 2])
    first = Roster.load(tmp_path / ROSTER_FILE)
    ring = Keyring.from_folder(tmp_path, TEAM, 0)
    a1, operator = codec(tmp_path, 1), codec(tmp_path, OPERATOR_ID)
    revoked = revoke_agents(tmp_path, [1])
    added = add_agents(tmp_path, [3])
    message = operator.encode_control("roster", added.to_body(), version=added.version)
    env = codec(tmp_path, 2).decode_control(message, sender=OPERATOR_ID, kind="roster")
    assert Roster.from_body(env.body, env.version) == added  # a body round trip keeps the operator's signature
    assert added.succeeds(first) is None and revoked.succeeds(first) is None
    assert "not newer" in first.succeeds(added)
    assert "lifts the revocation" in replace(added, version=9, revoked=frozenset()).succeeds(revoked)
    assert "another operator" in replace(added, version=9, operator=first.agents[2]).succeeds(first)
    assert "team" in replace(added, team="other").succeeds(first)
    with pytest.raises(ConfigError, match="signature does not match"):  # its own signature covers the version
        replace(added, version=9).check("update")
    status = a1.encode_control("status", {"round": 1})
    assert ring.verify(1, status[-64:], signed_digest(status[:-64])) and not ring.knows(3)
    ring.adopt(added)
    assert ring.roster == added and not ring.knows(1) and ring.knows(3)
    rejected("unknown_signer", Codec(CFG, None, 0, keyring=ring).open, status, sender=1)
    with pytest.raises(ValueError, match="shared-mode"):
        Keyring.shared(b"k" * 32, TEAM, 0).adopt(added)


def test_a_pushed_roster_is_taken_ignored_when_not_newer_or_refused_as_bad_roster(tmp_path):
    """transport.operator.check_update, which every agent runs on a roster pushed to it (``udon keys``): an operator-
    signed successor is taken, a replay or an older one passed on is ignored, and a signed roster that lifts a
    revocation, a roster whose own signature fails, or any roster for a team in shared mode is ``bad_roster``."""
    first = init_folder(tmp_path, TEAM, [0, 1, 2])
    operator, agent = codec(tmp_path, OPERATOR_ID), codec(tmp_path, 0)
    key = load_private_key(tmp_path / OPERATOR_FILE)

    def pushed(roster: Roster) -> bytes:
        return operator.encode_control("roster", roster.to_body(), version=roster.version)

    revoked = revoke_agents(tmp_path, [1])
    assert check_update(agent, pushed(revoked)) == (revoked, 2)
    agent.keyring.adopt(revoked)
    assert check_update(agent, pushed(revoked)) == (None, 2)  # the same one again, passed on by a peer
    lifted = replace(revoked, version=3, revoked=frozenset(), agents={**revoked.agents, 1: first.agents[1]})
    rejected("bad_roster", check_update, agent, pushed(lifted.signed(key)))  # signed, but lifts a revocation
    rejected("bad_roster", check_update, agent, pushed(replace(revoked, version=3)))  # its signature covers v2
    rejected("bad_signature", check_update, agent, codec(tmp_path, 2).encode_control("roster", revoked.to_body()))
    shared, shared_operator = (
        Codec(CFG, None, i, keyring=Keyring.shared(b"k" * 32, TEAM, i)) for i in (0, OPERATOR_ID)
    )
    message = shared_operator.encode_control("roster", revoked.to_body(), version=revoked.version)
    rejected("bad_roster", check_update, shared, message)  # no roster to replace


def test_a_rotated_team_key_reaches_the_listed_robots_only_and_the_old_seal_expires(tmp_path, monkeypatch):
    init_folder(tmp_path, TEAM, [0, 1, 2])
    old_key = (tmp_path / "team.key").read_bytes().strip()
    revoke_agents(tmp_path, [1])
    roster = rotate_team_key(tmp_path)
    new_key = (tmp_path / "team.key").read_bytes().strip()
    assert new_key != old_key and (tmp_path / PREVIOUS_KEY_FILE).read_bytes() == old_key + b"\n"
    for name in ("team.key", PREVIOUS_KEY_FILE):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o600, name
    assert (roster.version, roster.key_epoch, sorted(roster.team_keys)) == (3, 1, [0, 2])
    assert Roster.load(tmp_path / ROSTER_FILE) == roster  # the boxes are signed with the rest
    for agent in (0, 2):
        private = Keyring.from_folder(tmp_path, TEAM, agent).signing_key
        assert team_key_of(roster, agent, private) == new_key
    one = load_private_key(tmp_path / "agent_1.key")
    assert team_key_of(roster, 1, one) is None and open_box(one, roster.team_keys[0]) is None  # not its box
    text = (tmp_path / ROSTER_FILE).read_text()
    (tmp_path / ROSTER_FILE).write_text(text.replace(roster.team_keys[0].hex(), roster.team_keys[2].hex()))
    with pytest.raises(ConfigError, match="signature does not match"):  # a box swapped by hand
        Roster.load(tmp_path / ROSTER_FILE)
    assert "goes back" in replace(roster, version=9, key_epoch=0).succeeds(roster)
    # the seal: the new key seals; the old key's payloads open during the grace period only
    clock = [100.0]
    monkeypatch.setattr("transport.codec.seal.time.monotonic", lambda: clock[0])
    before = TeamSeal(old_key, encrypt=True)
    after = before.rotated(new_key, 60.0)
    assert after.holds(new_key) and before.rotated(old_key, 60.0) is before
    key = "udon/idteam/status/0"
    assert after.open(key, before.seal(key, b"hello")) == b"hello"
    rejected("bad_tag", before.open, key, after.seal(key, b"hi"))
    clock[0] = 161.0
    rejected("bad_tag", after.open, key, before.seal(key, b"late"))
