"""Which edges reports name as starved (udon_mesh/exchange/carried.py): the rule, its wording, odd statuses."""

from udon_mesh.exchange.carried import ADVICE, STARVED_MIN, Carried, budget_warning, status_link_notes


def test_an_edge_is_starved_when_half_the_maps_reaching_a_stage_were_replaced_there():
    assert not Carried(0, 1, offered=40, replaced=19).starved
    assert Carried(0, 1, offered=40, replaced=20).starved  # the link model's bucket (a declared rate)
    assert Carried(0, 1, offered=40, replaced=0, passed=10, superseded=5).starved  # the send slot of a real link
    # at 5 % success few maps reach the slot, so the slot's share is of those that passed, not of those offered
    assert Carried(0, 1, offered=200, replaced=0, passed=10, superseded=6).starved
    assert not Carried(0, 1, offered=STARVED_MIN - 1, replaced=STARVED_MIN - 1).starved  # too few to judge
    assert Carried(0, 1, offered=40, replaced=3).note() is None


def test_the_note_says_what_a_message_needs_and_what_the_link_carries():
    note = Carried(2, 0, offered=42, replaced=36, message_bytes=64_000, round_s=1.0, declared_rate=8_000).note()
    assert note is not None and note.startswith("edge 2 -> 0 did not carry its maps: 36 of its 42 maps")
    assert "64.0 kB a message every 1.00 s needs 64.0 kB/s; its declared rate is 8.0 kB/s" in note
    slot = Carried(0, 2, 160, 0, passed=160, superseded=120, message_bytes=64_000, round_s=0.5, confirmed_rate=31_200)
    assert "120 of the 160 maps for its link were replaced in the send slot" in str(slot.note())
    assert "needs 128.0 kB/s; the link carried 31.2 kB/s lately" in str(slot.note())
    assert "needs" not in str(Carried(0, 1, 10, 9).note())  # nothing known of the messages: the counts only


def test_status_notes_read_the_senders_edges_and_skip_what_they_cannot_read():
    edge = {"dst": 2, "offered": 160, "delivered": 160, "replaced": 0, "maps_superseded": 120}
    body = {"round_s": 0.52, "edges_out": [edge | {"bytes_offered": 160 * 64_000, "rate_bytes_per_s": 31_200.0}]}
    healthy = {"edges_out": [edge | {"dst": 1, "maps_superseded": 3}]}
    [note, advice] = status_link_notes({0: body, 1: healthy})
    assert note.startswith("edge 0 -> 2") and "64.0 kB a message every 0.52 s" in note
    assert advice == ADVICE and "map_budget" in advice and "--budget" in advice
    unknown = {"edges_out": [edge]}  # neither the round time nor the messages' bytes: the counts only
    assert "needs" not in status_link_notes({3: unknown})[0]
    odd = {
        0: {"edges_out": [{"dst": "x"}, 3]},
        1: {"edges_out": 5},
        2: {"round_s": "x", "edges_out": [{"dst": 1}]},
        3: {"edges_out": [{"dst": 1, "offered": 10, "replaced": 9, "policy": {"rate_bytes_per_s": "fast"}}]},
    }
    assert status_link_notes(odd) == [] and status_link_notes({1: healthy}) == []


def test_a_budget_beyond_what_the_declared_rate_carries_in_a_round_is_warned_of_before_a_run():
    warning = budget_warning(64_000, 8_000.0, 1.0)
    assert warning is not None and "8.0 kB/s carries in a round of 1 s (8000 B)" in warning
    assert "6400 B fits" in warning  # the budget a rate gives when none is set (80 % of a round's bytes)
    assert budget_warning(8_000, 8_000.0, 1.0) is None  # exactly a round's bytes: no wait
    assert budget_warning(None, 8_000.0, 1.0) is None and budget_warning(64_000, None, 1.0) is None
