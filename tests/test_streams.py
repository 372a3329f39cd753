"""What the onboard node asks of an autopilot's streams (``onboard.streams``), on a clock the
test sets: PX4 streams most of it unasked, ArduPilot nothing, and a rebooted autopilot forgets
every interval it was asked for."""

from __future__ import annotations

from onboard import streams as st
from onboard.streams import Request, StreamKeeper, wanted_messages

ATT, POS, EXT = st.MSG_ATTITUDE, st.MSG_LOCAL_POSITION_NED, st.MSG_EXTENDED_SYS_STATE
DS, OD = st.MSG_DISTANCE_SENSOR, st.MSG_OBSTACLE_DISTANCE


def keeper(ranges: bool = True) -> StreamKeeper:
    """Set points at 20 Hz (ATTITUDE and LOCAL_POSITION_NED wanted at 40 Hz), guard at 50."""
    k = StreamKeeper(wanted_messages(20.0, 50.0, ranges))
    k.start(0.0)
    return k


def feed(k: StreamKeeper, rates_hz: dict[int, float], t0: float, t1: float) -> None:
    """Messages at the given rates from ``t0`` to ``t1`` (s)."""
    for msg_id, rate in rates_hz.items():
        n = int((t1 - t0) * rate)
        for i in range(n):
            k.seen(msg_id, t0 + (i + 0.5) / rate)


def drain_accepting(k: StreamKeeper, t: float) -> list[Request]:
    """Every request due at ``t``, each SET_MESSAGE_INTERVAL answered ACCEPTED at once."""
    out = []
    while batch := k.due(t):
        out += batch
        for r in batch:
            if r.kind == "interval":
                k.answered(0, t)
    return out


def test_what_is_wanted_and_at_what_rate() -> None:
    wanted = {w.name: w for w in wanted_messages(20.0, 50.0, True)}
    assert wanted["ATTITUDE"].rate_hz == 40.0  # twice the set point rate
    assert wanted["LOCAL_POSITION_NED"].rate_hz == 40.0
    assert wanted["DISTANCE_SENSOR"].rate_hz == wanted["OBSTACLE_DISTANCE"].rate_hz == 50.0
    assert wanted["ATTITUDE"].stream_id == st.MAV_DATA_STREAM_EXTRA1
    assert wanted["DISTANCE_SENSOR"].stream_id == st.MAV_DATA_STREAM_EXTRA3
    assert {w.name for w in wanted_messages(20.0, 50.0, False)} == {
        "ATTITUDE", "LOCAL_POSITION_NED", "EXTENDED_SYS_STATE"}


def test_nothing_is_asked_while_observing() -> None:
    k = keeper()
    assert k.due(0.5) == [] and k.missing(0.5) == []


def test_a_px4_that_streams_unasked_is_asked_only_for_what_is_too_slow() -> None:
    k = keeper(ranges=False)
    feed(k, {ATT: 100.0, POS: 30.0, EXT: 5.0}, 0.0, 1.0)
    sent = drain_accepting(k, 1.0)
    assert sent == [Request("interval", POS, 40.0)]  # 30 Hz < 0.8 x 40 Hz
    assert sent[0].interval_us == 25_000.0
    assert k.counts.acknowledged == {"LOCAL_POSITION_NED": 1}


def test_an_ardupilot_that_sends_nothing_is_asked_for_each_message_one_at_a_time() -> None:
    k = keeper()
    first = k.due(1.0)
    assert first == [Request("interval", ATT, 40.0)]
    assert k.due(1.1) == []  # the COMMAND_ACK names no message: one command in flight
    k.answered(0, 1.1)
    rest = drain_accepting(k, 1.2)
    assert [r.ident for r in rest] == [POS, EXT, DS, OD]
    assert all(r.kind == "interval" for r in rest)
    assert sum(k.counts.interval_requests.values()) == 5
    assert sum(k.counts.acknowledged.values()) == 5


def test_a_refused_request_falls_back_to_request_data_stream() -> None:
    k = keeper(ranges=False)
    assert k.due(1.0)[0].ident == ATT
    k.answered(3, 1.0)  # MAV_RESULT_UNSUPPORTED
    sent = k.due(1.0)  # the fallback goes at once (it is unanswered), then the next message
    assert sent == [Request("data_stream", st.MAV_DATA_STREAM_EXTRA1, 40.0),
                    Request("interval", POS, 40.0)]
    k.answered(0, 1.0)
    drain_accepting(k, 1.0)
    assert k.counts.refused == {"ATTITUDE: unsupported": 1}
    assert k.counts.data_stream_requests == {"EXTRA1": 1}


def test_an_unanswered_request_is_sent_again_then_falls_back() -> None:
    k = keeper(ranges=False)
    assert k.due(1.0) == [Request("interval", ATT, 40.0)]
    assert k.due(1.5) == []
    assert k.due(2.0) == [Request("interval", ATT, 40.0)]  # a second try
    again = k.due(3.0)  # unanswered twice: the fallback, then the next message
    assert again[0] == Request("data_stream", st.MAV_DATA_STREAM_EXTRA1, 40.0)
    assert again[1] == Request("interval", POS, 40.0)
    assert k.counts.unanswered == {"ATTITUDE": 2}


def test_one_message_of_the_ranges_satisfies_them() -> None:
    """ArduPilot sends its proximity sectors as DISTANCE_SENSOR and no OBSTACLE_DISTANCE."""
    k = keeper()
    feed(k, {ATT: 50.0, POS: 50.0, EXT: 5.0, DS: 80.0}, 0.0, 5.0)
    assert drain_accepting(k, 5.0) == []
    assert k.missing(5.0) == []


def test_what_still_does_not_arrive_is_reported_once_the_requests_had_their_chance() -> None:
    k = keeper()
    feed(k, {POS: 50.0, EXT: 5.0}, 0.0, 5.0)
    drain_accepting(k, 1.0)
    assert k.missing(3.9) == []
    missing = k.missing(4.0)
    assert [w.group for w in missing] == ["ATTITUDE", "ranges"]
    assert k.stats(4.0)["missing"] == ["ATTITUDE", "DISTANCE_SENSOR"]


def test_a_message_that_stops_is_asked_for_again() -> None:
    """A rebooted autopilot forgets its intervals; the node asks again every REASK_S."""
    k = keeper(ranges=False)
    drain_accepting(k, 1.0)
    feed(k, {ATT: 40.0, POS: 40.0, EXT: 5.0}, 1.0, 10.0)
    assert drain_accepting(k, 10.0) == []
    stopped = 10.0 + st.MISSING_S + 0.1
    sent = drain_accepting(k, stopped)
    assert {r.ident for r in sent} == {ATT, POS, EXT}
    assert drain_accepting(k, stopped + 1.0) == []  # not before REASK_S
    assert {r.ident for r in drain_accepting(k, stopped + st.REASK_S)} == {ATT, POS, EXT}


def test_an_autopilot_that_returns_is_observed_and_asked_anew() -> None:
    k = keeper(ranges=False)
    drain_accepting(k, 1.0)
    k.stop()
    assert k.due(5.0) == [] and k.missing(50.0) == []
    k.start(60.0)
    assert k.due(60.5) == []
    assert k.due(61.0) == [Request("interval", ATT, 40.0)]
    assert k.counts.restarts == 1


def test_the_missing_line_names_the_message_the_link_and_the_fix() -> None:
    wanted = {w.name: w for w in wanted_messages(20.0, 50.0, True)}
    line = st.missing_line(wanted["ATTITUDE"], "ardupilot", "tcp:127.0.0.1:5762")
    assert line == ("autopilot sends no ATTITUDE on tcp:127.0.0.1:5762: allow message-interval "
                    "requests or set its stream rate (SRn_EXTRA1 / MAVn_EXTRA1, n its port)")
    ranges = st.missing_line(wanted["DISTANCE_SENSOR"], "ardupilot", "udpin:0.0.0.0:14540")
    assert "DISTANCE_SENSOR / OBSTACLE_DISTANCE" in ranges and "SRn_EXTRA3" in ranges
    px4 = st.missing_line(wanted["ATTITUDE"], "px4", "udpin:0.0.0.0:14540")
    assert "mavlink stream -s ATTITUDE -r 40" in px4
    assert "\n" not in line + ranges + px4


def test_a_denied_obstacle_distance_needs_no_fallback_when_distance_sensor_was_granted() -> None:
    """Measured on ArduCopter 4.7: DISTANCE_SENSOR ACCEPTED, OBSTACLE_DISTANCE DENIED (it
    never sends one); and EXTENDED_SYS_STATE is in no data stream, so it has no fallback."""
    k = keeper()
    results = {ATT: 0, POS: 0, EXT: 4, DS: 0, OD: 2}
    sent: list[Request] = []
    while batch := k.due(1.0):
        sent += batch
        for r in batch:
            if r.kind == "interval":
                k.answered(results[r.ident], 1.0)
    assert [r.kind for r in sent] == ["interval"] * 5
    assert k.counts.refused == {"EXTENDED_SYS_STATE: failed": 1,
                                "OBSTACLE_DISTANCE: denied": 1}
    wanted = {w.name: w for w in wanted_messages(20.0, 50.0, True)}
    line = st.missing_line(wanted["EXTENDED_SYS_STATE"], "ardupilot", "tcp:127.0.0.1:5762")
    assert line.endswith("allow message-interval requests (no stream rate parameter carries it)")
