"""The job delivery protocol as a pure state machine (fusemap/jobs/delivery.py), driven without a
bus: every phase (streaming, draining, mapping, live, ended) against every event, with the time
given to each call (no clock, no sleeps), and random event sequences against the machine's
invariants. The protocol is docs/architecture.md's "Delivery"; the texts are the ones the old
runner gave (its ``delivery_verdict``), word for word."""

from __future__ import annotations

import random
from collections import Counter

import pytest

from fusemap.jobs.delivery import (
    Delivery,
    End,
    EndOfStreamRefused,
    GiveUp,
    Phase,
    PollSource,
    PublishCancel,
    PublishEndOfStream,
    QueryMap,
    Resend,
    TakeOver,
    Timing,
    delivery_verdict,
)
from fusemap.jobs.model import JobState

T = Timing()            # stall 120 s, map 60 s, eos every 2 s, 3 rounds, quiet 3 s, lost 15 s, poll 2 s, live 0.5 s
SOURCE = "source-7"
ERR = "fusion: depth image is empty"
STOPPED = f"the source service {SOURCE} stopped while streaming the job"
LOST_STREAM = (f"the source service {SOURCE} lost the job's stream (it restarted?) before it knew the "
               "source's frames")
LIVE_AFTER = "(a live job has no source to re-send them from)"


def eos(frames: int, *skip: int) -> PublishEndOfStream:
    return PublishEndOfStream(frames, tuple(skip))


def timed_out(seconds: str, integrated: int, sent: int) -> End:
    return End(JobState.FAILED, f"the mapper did not complete the map in time: no progress for {seconds} s "
                                f"({integrated} of {sent} frames integrated; is the mapper up?)")


def started(timing: Timing = T) -> Delivery:
    """A scene's job whose source instance took it at t = 0."""
    return Delivery(timing, 0.0, source_instance=SOURCE)


def in_mapping(total: int = 10, fused=None, failed=(), timing: Timing = T) -> Delivery:
    """A job whose source sent ``total`` frames (at 0.25), ``fused`` (all by default) and ``failed``
    at 0.5, and ended its stream at 1.0: in MAPPING since 1.0, the end-of-stream published once."""
    d = started(timing)
    assert d.source_status("streaming", total, total, "", 0.25) == []
    for q in range(total) if fused is None else fused:
        assert d.fused(q, 0.5) is True
    for q in failed:
        assert d.failed(q, ERR, 0.5) is True
    assert d.source_status("ended", total, total, "", 1.0) == [eos(total, *sorted(failed)), QueryMap()]
    assert d.phase is Phase.MAPPING
    return d


def draining() -> Delivery:
    """5 frames sent, 3 fused at 0.5, the stream ended at 1.0: DRAINING."""
    d = started()
    assert d.source_status("streaming", 5, 5, "", 0.25) == []
    for q in range(3):
        d.fused(q, 0.5)
    assert d.source_status("ended", 5, 5, "", 1.0) == []
    assert d.phase is Phase.DRAINING
    return d


def live() -> Delivery:
    """A live job (a robot bridge streams), its map first asked at 1.0."""
    d = Delivery(T, 0.0, live=True)
    assert d.phase is Phase.LIVE
    assert d.tick(1.0) == [QueryMap()]
    return d


def streaming() -> Delivery:
    """3 of 5 frames sent, as the source said at 1.0."""
    d = started()
    assert d.source_status("streaming", 3, 5, "", 1.0) == []
    assert d.phase is Phase.STREAMING
    return d


def cancelling() -> Delivery:
    """A job cancelled at 1.0 while its source streamed: the source told to stop, not yet stopped."""
    d = streaming()
    assert d.cancel(1.0) == [PublishCancel()]
    assert d.phase is Phase.CANCELLING
    return d


def ended() -> Delivery:
    d = cancelling()
    assert d.source_status("cancelled", 3, 5, "", 1.0) == [End(JobState.CANCELLED)]
    return d


LIVE_IDLE = ("no frame of this live job for 10 s: it ended without its end-of-stream (the bridge stopped?); "
             "its map so far stays with the mapper")

# -- every phase against every event ------------------------------------------------------------------
PHASES = {"streaming": streaming, "draining": draining, "mapping": lambda: in_mapping(total=5), "live": live,
          "cancelling": cancelling, "ended": ended}
EVENTS = {
    "tick": lambda d: d.tick(1.25),
    "tick much later": lambda d: d.tick(100.0),
    "complete snapshot": lambda d: d.snapshot(5, True, [], 1.25),
    "partial snapshot": lambda d: d.snapshot(2, False, [3, 4], 1.25),
    "cancel": lambda d: d.cancel(1.25),
    "source ended": lambda d: d.source_status("ended", 5, 5, "", 1.25),
    "source failed": lambda d: d.source_status("failed", 5, 5, "disk full", 1.25),
    "source cancelled": lambda d: d.source_status("cancelled", 5, 5, "", 1.25),
    "sources gone": lambda d: d.sources(False, False, 1.25),
}
S, D, M, L, C, E = Phase.STREAMING, Phase.DRAINING, Phase.MAPPING, Phase.LIVE, Phase.CANCELLING, Phase.ENDED
CANCELLED = End(JobState.CANCELLED)
COMPLETED = End(JobState.COMPLETED)
MATRIX = {   # (phase, event): (the actions, the phase after)
    ("streaming", "tick"): ([], S),
    # 99 s without a word from a source that is up, but no poll answered that it has no such
    # stream (a busy source): polled again, no take-over
    ("streaming", "tick much later"): ([PollSource()], S),
    ("streaming", "complete snapshot"): ([], S),
    ("streaming", "partial snapshot"): ([], S),
    ("streaming", "cancel"): ([PublishCancel()], C),    # ends when the source has stopped
    ("streaming", "source ended"): ([], D),          # nothing fused yet, not quiet for 3 s
    ("streaming", "source failed"): ([End(JobState.FAILED, "disk full")], E),
    ("streaming", "source cancelled"): ([CANCELLED], E),
    ("streaming", "sources gone"): ([], S),          # gone for 15 s fails the job
    ("draining", "tick"): ([], D),
    ("draining", "tick much later"): ([eos(5), QueryMap()], M),
    ("draining", "complete snapshot"): ([], D),
    ("draining", "partial snapshot"): ([], D),
    ("draining", "cancel"): ([CANCELLED], E),
    ("draining", "source ended"): ([], D),
    ("draining", "source failed"): ([], D),
    ("draining", "source cancelled"): ([], D),
    ("draining", "sources gone"): ([], D),
    ("mapping", "tick"): ([QueryMap()], M),
    ("mapping", "tick much later"): ([eos(5), timed_out("60", 0, 5)], E),
    ("mapping", "complete snapshot"): ([COMPLETED], E),
    ("mapping", "partial snapshot"): ([], M),        # quiet for 0.25 s only: no re-send round yet
    ("mapping", "cancel"): ([CANCELLED], E),
    ("mapping", "source ended"): ([], M),
    ("mapping", "source failed"): ([], M),
    ("mapping", "source cancelled"): ([], M),
    ("mapping", "sources gone"): ([], M),
    ("live", "tick"): ([], L),                       # asked at 1.0, next at 1.5
    ("live", "tick much later"): ([QueryMap()], L),  # no map timeout for a live job
    ("live", "complete snapshot"): ([COMPLETED], E),
    ("live", "partial snapshot"): ([], L),           # never a re-send: no source
    ("live", "cancel"): ([PublishCancel(), CANCELLED], E),
    ("live", "source ended"): ([], L),
    ("live", "source failed"): ([], L),
    ("live", "source cancelled"): ([], L),
    ("live", "sources gone"): ([], L),
    ("cancelling", "tick"): ([], C),
    ("cancelling", "tick much later"): ([CANCELLED], E),   # the source did not say: ends after source_poll
    ("cancelling", "complete snapshot"): ([], C),
    ("cancelling", "partial snapshot"): ([], C),
    ("cancelling", "cancel"): ([], C),
    ("cancelling", "source ended"): ([CANCELLED], E),
    ("cancelling", "source failed"): ([CANCELLED], E),
    ("cancelling", "source cancelled"): ([CANCELLED], E),
    ("cancelling", "sources gone"): ([CANCELLED], E),
    **{("ended", event): ([], E) for event in EVENTS},
}


def test_the_matrix_names_every_phase_and_every_event():
    assert set(MATRIX) == {(p, e) for p in PHASES for e in EVENTS}
    assert {p.value for p in Phase} == set(PHASES)


@pytest.mark.parametrize("phase,event", sorted(MATRIX))
def test_each_phase_answers_each_event(phase, event):
    d = PHASES[phase]()
    actions, after = MATRIX[phase, event]
    assert EVENTS[event](d) == actions
    assert d.phase is after
    assert d.ended is (after is Phase.ENDED)


# -- STREAMING ------------------------------------------------------------------------------------------
def test_the_source_status_sets_the_frames_sent_and_total():
    d = started()
    assert d.source_status("streaming", 5, 20, "", 0.5) == []
    assert d.source_status("streaming", 3, None, "", 0.75) == []      # an older status: no step back
    assert (d.frames_sent, d.frames_total, d.source_state, d.source_heard) == (5, 20, "streaming", 0.75)


def test_the_source_is_polled_every_source_poll_seconds():
    d = started()
    assert d.source_status("streaming", 1, 10, "", 0.5) == []
    assert d.tick(2.0) == []                          # 2 s since the start: not yet more than 2
    assert d.tick(2.25) == [PollSource()]
    assert d.tick(4.0) == []
    assert d.source_status("streaming", 2, 10, "", 4.0) == []
    assert d.tick(4.5) == [PollSource()]
    assert d.last_poll == 4.5


def test_the_source_ending_with_every_frame_fused_or_failed_goes_to_mapping_at_once():
    d = started()
    d.source_status("streaming", 4, 4, "", 0.25)
    for q in (0, 2, 3):
        assert d.fused(q, 0.5) is True
    assert d.failed(1, ERR, 0.5) is True
    assert d.source_status("ended", 4, 4, "", 1.0) == [eos(4, 1), QueryMap()]
    assert d.phase is Phase.MAPPING


@pytest.mark.parametrize("error,message", [
    ("camera unplugged", "camera unplugged"),
    ("", "the source failed"),
])
def test_a_failed_source_fails_the_job_with_its_error(error, message):
    d = started()
    assert d.source_status("failed", 3, 10, error, 1.0) == [End(JobState.FAILED, message)]
    assert d.source_error == message
    assert d.ended


def test_a_failed_source_after_frame_errors_names_the_failed_seqs():
    d = started()
    d.source_status("streaming", 8, 10, "", 0.25)
    for q in (2, 3, 4, 7):
        d.failed(q, ERR if q == 2 else "fusion: later error", 0.5)
    assert d.source_status("failed", 8, 10, "camera unplugged", 1.0) == [End(JobState.FAILED, (
        "camera unplugged (4 frames failed in fusion, seqs 2-4, 7; first error: fusion: depth image is empty)"))]


def test_a_cancelled_source_cancels_the_job_without_publishing_a_cancel():
    assert started().source_status("cancelled", 3, 10, "", 1.0) == [End(JobState.CANCELLED)]


def test_the_source_state_after_its_end_of_stream_stays_ended():
    d = draining()
    assert d.source_status("failed", 5, 5, "late", 1.25) == []
    assert (d.source_state, d.source_error) == ("ended", None)


def test_a_source_gone_for_source_lost_seconds_fails_the_job_naming_the_instance():
    d = started()
    assert d.source_status("streaming", 2, 10, "", 0.25) == []
    assert d.sources(False, True, 1.0) == []
    assert d.lost_since == 1.0
    assert d.tick(2.5) == [PollSource()]              # polled, never taken over while it is gone
    assert d.tick(16.0) == [PollSource()]             # 15 s gone: not yet more than 15
    assert d.tick(16.25) == [End(JobState.FAILED, STOPPED)]


def test_a_source_back_within_source_lost_keeps_the_job():
    d = started()
    d.source_status("streaming", 2, 10, "", 0.25)
    assert d.sources(False, True, 1.0) == []
    assert d.source_status("streaming", 4, 10, "", 10.0) == [PollSource()]
    assert d.sources(True, True, 12.0) == []
    assert d.lost_since is None
    assert d.tick(16.25) == [PollSource()]
    assert d.phase is Phase.STREAMING


def test_a_source_up_but_silent_for_source_lost_lost_the_stream_and_the_delivery_takes_over():
    d = started()
    assert d.source_status("streaming", 4, 10, "", 1.0) == []
    d.fused(0, 1.0)
    assert d.tick(2.5) == [PollSource()]
    assert d.source_unaware(3.0) == []                # the poll: "no stream of that job here"
    assert d.tick(16.0) == [PollSource()]             # 15 s silent: not yet more than 15
    assert d.tick(17.0) == []                         # polled 1 s ago
    assert d.tick(18.5) == [TakeOver(4, 10), eos(10), QueryMap()]
    assert (d.phase, d.frames_sent, d.heard, d.last_round) == (Phase.MAPPING, 10, 15.5, 18.5)
    missing = list(range(1, 10))
    assert d.snapshot(1, False, missing, 21.0) == []
    assert d.snapshot(1, False, missing, 21.5) == [Resend(tuple(missing), 1)]
    assert d.frames_resent == 9


def test_a_source_that_lost_the_stream_before_it_knew_its_frames_fails_the_job():
    d = started()
    assert d.source_status("streaming", 4, None, "", 1.0) == []
    assert d.tick(2.5) == [PollSource()]
    d.source_unaware(3.0)
    assert d.tick(18.5) == [End(JobState.FAILED, LOST_STREAM)]


def test_a_silent_source_whose_polls_go_unanswered_is_not_taken_over():
    """A busy source answers no poll: silence alone is no lost stream (the polls go on), and a
    status heard after an unaware answer cancels it."""
    d = started()
    assert d.source_status("streaming", 4, 10, "", 1.0) == []
    assert d.tick(18.5) == [PollSource()]
    assert d.tick(60.0) == [PollSource()] and d.phase is Phase.STREAMING
    d.source_unaware(61.0)
    assert d.source_status("streaming", 5, 10, "", 62.0) == []       # it knows the job after all
    assert d.tick(63.0) == [PollSource()] and d.phase is Phase.STREAMING


# -- DRAINING ---------------------------------------------------------------------------------------------
def test_draining_goes_to_mapping_when_every_frame_is_fused_or_failed():
    d = draining()
    assert d.tick(3.0) == []
    assert d.fused(3, 3.0) is True
    assert d.tick(3.25) == []
    assert d.failed(4, ERR, 3.5) is True
    assert d.tick(3.5) == [eos(5, 4), QueryMap()]
    assert d.phase is Phase.MAPPING


@pytest.mark.parametrize("stall,resend_wait,quiet", [(120.0, 3.0, 3.0), (1.0, 3.0, 1.0), (2.0, 5.0, 2.0)])
def test_draining_goes_to_mapping_when_quiet_for_the_shorter_of_stall_timeout_and_resend_wait(
        stall, resend_wait, quiet):
    d = Delivery(Timing(stall_timeout=stall, resend_wait=resend_wait), 0.0, source_instance=SOURCE)
    d.source_status("streaming", 5, 5, "", 0.25)
    for q in range(3):
        d.fused(q, 0.5)
    assert d.source_status("ended", 5, 5, "", 0.75) == []
    assert d.tick(0.5 + quiet) == []                  # quiet for exactly that long: not yet more
    assert d.tick(0.5 + quiet + 0.25) == [eos(5), QueryMap()]   # the lost frames are not skipped
    assert d.phase is Phase.MAPPING


# -- MAPPING: the end-of-stream, the map, the verdict ---------------------------------------------------------
def test_the_end_of_stream_is_published_again_every_eos_interval_while_the_map_is_asked():
    d = in_mapping(fused=range(8), failed=[9, 8])
    assert d.tick(1.5) == [QueryMap()]
    assert d.tick(2.75) == [QueryMap()]
    assert d.tick(3.0) == [eos(10, 8, 9), QueryMap()]
    assert d.tick(4.5) == [QueryMap()]
    assert d.tick(5.0) == [eos(10, 8, 9), QueryMap()]
    assert d.last_eos == 5.0


def test_a_complete_map_with_every_frame_completes_the_job():
    d = in_mapping()
    assert d.snapshot(6, False, None, 1.5) == []      # the mapper has not got the end-of-stream
    assert d.snapshot(10, True, [], 2.0) == [End(JobState.COMPLETED)]
    assert (d.frames_integrated, d.missing_seqs, d.missing_unknown) == (10, set(), 0)


def test_a_complete_map_without_the_failed_frames_degrades_the_job():
    d = in_mapping(fused=[q for q in range(10) if q != 3], failed=[3])
    assert d.snapshot(9, True, [3], 2.0) == [End(JobState.DEGRADED, (
        "1 of 10 frames are not in the map: 1 failed in fusion (seqs 3; first error: "
        "fusion: depth image is empty)"))]
    assert d.missing_seqs == set()


def test_a_complete_map_whose_every_frame_failed_fails_the_job():
    d = in_mapping(total=4, fused=[], failed=range(4))
    assert d.snapshot(0, True, [0, 1, 2, 3], 2.0) == [End(JobState.FAILED, (
        "fusion failed every frame (4 of 4; seqs 0-3): first error: fusion: depth image is empty"))]


def test_a_complete_map_with_missing_frames_names_them_and_the_rounds():
    d = in_mapping()
    assert d.snapshot(8, True, [7, 8], 2.0) == [End(JobState.DEGRADED, (
        "2 of 10 frames are not in the map: 2 lost on the way and not recovered after 0 re-send rounds "
        "(seqs 7-8)"))]
    assert d.missing_seqs == {7, 8}


def test_a_complete_map_with_no_frame_fails_the_job():
    d = in_mapping(total=3)
    assert d.snapshot(0, True, [0, 1, 2], 2.0) == [End(JobState.FAILED, (
        "no frame reached the map: 3 of 3 frames are missing: 3 lost on the way and not recovered after 0 "
        "re-send rounds (seqs 0-2)"))]


def test_a_mapper_that_does_not_name_what_it_lacks_is_checked_by_count():
    d = in_mapping(fused=range(9), failed=[9])
    assert d.snapshot(7, True, None, 2.0) == [End(JobState.DEGRADED, (
        "3 of 10 frames are not in the map: 1 failed in fusion (seqs 9; first error: fusion: depth image is empty); "
        "2 lost on the way (the mapper does not say which)"))]
    assert (d.missing_seqs, d.missing_unknown) == (set(), 2)


# -- MAPPING: re-send rounds --------------------------------------------------------------------------------
def test_missing_frames_are_resent_after_resend_wait_of_quiet_then_given_up_after_resend_rounds():
    d = in_mapping()                                  # quiet since 1.0 (entered), heard at 0.5
    lacks = [8, 9]
    assert d.snapshot(8, False, lacks, 3.5) == []
    assert d.snapshot(8, False, lacks, 4.0) == [Resend((8, 9), 1)]
    assert (d.rounds, d.frames_resent) == (1, 2)
    assert d.snapshot(8, False, lacks, 6.5) == []     # 2.5 s since the last round
    assert d.snapshot(8, False, lacks, 7.0) == [Resend((8, 9), 2)]
    assert d.snapshot(8, False, lacks, 10.0) == [Resend((8, 9), 3)]
    assert (d.rounds, d.frames_resent) == (3, 6)
    assert d.snapshot(8, False, lacks, 13.0) == [GiveUp((8, 9), 3), eos(10, 8, 9)]
    assert (d.given_up, d.missing_seqs, d.rounds, d.frames_resent) == ({8, 9}, {8, 9}, 3, 6)
    assert d.snapshot(8, False, lacks, 16.0) == []    # what is given up is not asked again
    assert d.tick(14.0) == [QueryMap()]               # the give-up's end-of-stream counts as the last one
    assert d.tick(15.0) == [eos(10, 8, 9), QueryMap()]
    assert d.snapshot(8, True, lacks, 16.5) == [End(JobState.DEGRADED, (
        "2 of 10 frames are not in the map: 2 lost on the way and not recovered after 3 re-send rounds "
        "(seqs 8-9)"))]
    assert (d.frames_integrated, d.missing_seqs) == (8, {8, 9})


def test_frames_recovered_by_a_round_complete_the_job():
    d = in_mapping()
    assert d.snapshot(8, False, [8, 9], 4.0) == [Resend((8, 9), 1)]
    assert d.fused(8, 4.5) is False                   # replayed: not new, but heard
    assert d.snapshot(9, False, [9], 7.0) == []       # quiet since 4.5 only
    assert d.snapshot(9, False, [9], 7.5) == [Resend((9,), 2)]
    assert d.snapshot(10, True, [], 8.0) == [End(JobState.COMPLETED)]
    assert (d.frames_resent, d.rounds) == (3, 2)


def test_one_round_is_said_in_the_singular():
    d = in_mapping()
    assert d.snapshot(9, False, [9], 4.0) == [Resend((9,), 1)]
    assert d.snapshot(9, True, [9], 5.0) == [End(JobState.DEGRADED, (
        "1 of 10 frames are not in the map: 1 lost on the way and not recovered after 1 re-send round (seqs 9)"))]


def test_frames_that_failed_in_fusion_are_never_resent():
    d = in_mapping(fused=[q for q in range(10) if q != 3], failed=[3])
    assert d.snapshot(8, False, [3, 8], 4.0) == [Resend((8,), 1)]
    assert d.snapshot(8, False, [3], 100.0) == []     # only a failed one missing: nothing to re-send


def test_with_no_rounds_allowed_lost_frames_are_given_up_and_skipped_with_the_failed_ones():
    d = in_mapping(fused=[q for q in range(10) if q != 3], failed=[3], timing=Timing(resend_rounds=0))
    assert d.snapshot(8, False, [3, 8], 4.0) == [GiveUp((8,), 0), eos(10, 3, 8)]
    assert d.snapshot(8, True, [3, 8], 4.5) == [End(JobState.DEGRADED, (
        "2 of 10 frames are not in the map: 1 failed in fusion (seqs 3; first error: fusion: depth image is empty); "
        "1 lost on the way and not recovered after 0 re-send rounds (seqs 8)"))]


def test_a_round_waits_for_quiet_since_the_last_fused_message_or_frame_error():
    d = in_mapping()
    assert d.fused(5, 3.5) is False                   # a replay is progress
    assert d.snapshot(8, False, [8, 9], 6.0) == []
    assert d.failed(5, ERR, 6.25) is False            # a FrameError of a fused seq: not counted, but heard
    assert d.failed_seqs == set()
    assert d.snapshot(8, False, [8, 9], 9.0) == []
    assert d.snapshot(8, False, [8, 9], 9.25) == [Resend((8, 9), 1)]


def test_no_resend_while_the_mapper_does_not_name_what_it_lacks():
    d = in_mapping()
    assert d.snapshot(8, False, None, 50.0) == []
    assert d.rounds == 0


def test_with_no_source_alive_the_round_is_spent_with_the_frames_unsent():
    d = in_mapping()
    assert d.sources(False, False, 2.0) == []
    assert d.snapshot(8, False, [8, 9], 4.0) == [Resend((), 1, (8, 9))]
    assert (d.rounds, d.frames_resent) == (1, 0)
    assert d.sources(False, True, 5.0) == []          # another instance is up: it re-sends
    assert d.snapshot(8, False, [8, 9], 7.0) == [Resend((8, 9), 2)]
    assert (d.rounds, d.frames_resent) == (2, 2)


# -- fused and failed frames ---------------------------------------------------------------------------------
def test_a_frame_fused_after_its_frame_error_is_fused_after_all():
    d = in_mapping(fused=range(9), failed=[9])
    assert d.fused(9, 2.0) is True
    assert (d.failed_seqs, 9 in d.fused_seqs) == (set(), True)
    assert d.tick(3.0) == [eos(10), QueryMap()]       # no longer skipped
    assert d.snapshot(10, True, [], 3.5) == [End(JobState.COMPLETED)]


def test_a_replayed_fused_seq_is_not_new_but_is_heard():
    d = started()
    assert d.fused(4, 1.0) is True
    assert d.fused(4, 2.5) is False
    assert (d.fused_seqs, d.heard) == ({4}, 2.5)


def test_a_frame_error_counts_once_and_keeps_the_first_error():
    d = started()
    assert d.failed(2, "fusion: " + "x" * 2000, 1.0) is True
    assert d.failed(2, "fusion: again", 1.5) is False
    assert d.failed(3, "fusion: other", 2.0) is True
    assert d.fused(4, 2.0) is True
    assert d.failed(4, "fusion: too late", 2.5) is False
    assert (d.failed_seqs, d.frame_error, d.heard) == ({2, 3}, ("fusion: " + "x" * 2000)[:1000], 2.5)


# -- MAPPING: the map's timeout --------------------------------------------------------------------------------
def test_no_progress_for_map_timeout_fails_the_job():
    d = in_mapping(timing=Timing(map_timeout=5.0))
    assert d.tick(3.0) == [eos(10), QueryMap()]
    assert d.tick(5.0) == [eos(10), QueryMap()]
    assert d.tick(6.0) == [QueryMap()]                # 5 s without progress: not yet more
    assert d.tick(6.5) == [timed_out("5", 0, 10)]


def test_map_timeout_counts_from_the_last_change_of_the_frames_integrated():
    d = in_mapping(timing=Timing(map_timeout=5.0))
    assert d.snapshot(4, False, None, 3.0) == []
    assert d.snapshot(4, False, None, 6.0) == []      # the same frames: no progress
    assert d.tick(8.5) == [eos(10), timed_out("5", 4, 10)]


def test_a_new_frame_integrated_or_a_fused_message_is_progress():
    integrated = in_mapping(timing=Timing(map_timeout=5.0))
    integrated.snapshot(4, False, None, 3.0)
    assert integrated.snapshot(5, False, None, 8.0) == []
    assert integrated.tick(8.5) == [eos(10), QueryMap()]
    heard = in_mapping(timing=Timing(map_timeout=5.0))
    assert heard.fused(2, 5.5) is False
    assert heard.tick(8.5) == [eos(10), QueryMap()]
    assert heard.tick(10.5) == [eos(10), QueryMap()]
    assert heard.tick(10.75) == [timed_out("5", 0, 10)]


def test_the_timeout_message_gives_the_seconds_as_set():
    d = in_mapping(timing=Timing(map_timeout=2.5))
    assert d.tick(3.75) == [eos(10), timed_out("2.5", 0, 10)]


# -- cancel and the end ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("phase,actions", [
    ("draining", [CANCELLED]),
    ("mapping", [CANCELLED]),
    ("live", [PublishCancel(), CANCELLED]),
    ("ended", []),
])
def test_a_cancel_after_the_stream_ends_the_job_at_once(phase, actions):
    d = PHASES[phase]()
    assert d.cancel(2.0) == actions
    assert d.ended


def test_a_cancel_while_streaming_stops_the_stream_and_ends_when_the_source_has_stopped():
    d = cancelling()
    assert d.cancelled_at == 1.0
    assert d.cancel(1.5) == []                        # told once
    assert d.tick(3.0) == []                          # source_poll seconds: not yet more
    assert d.tick(3.25) == [CANCELLED]


def test_a_cancel_while_streaming_ends_at_once_when_the_source_instance_is_gone():
    d = cancelling()
    assert d.sources(False, True, 1.25) == [CANCELLED]


def test_a_cancelling_job_ignores_the_map_and_frames():
    d = cancelling()
    assert d.fused(0, 1.5) is True
    assert d.snapshot(1, True, [], 1.5) == []
    assert d.phase is Phase.CANCELLING


def _completed():
    d = in_mapping()
    assert d.snapshot(10, True, [], 2.0) == [COMPLETED]
    return d


def _timed_out():
    d = in_mapping()
    assert d.tick(100.0) == [eos(10), timed_out("60", 0, 10)]
    return d


def _source_failed():
    d = started()
    assert d.source_status("failed", 0, None, "no such file", 1.0) == [End(JobState.FAILED, "no such file")]
    return d


def _live_completed():
    d = live()
    assert d.snapshot(3, True, [], 2.0) == [COMPLETED]
    return d


@pytest.mark.parametrize("end", [ended, _completed, _timed_out, _source_failed, _live_completed])
def test_nothing_happens_after_the_end(end):
    d = end()
    assert d.tick(200.0) == []
    assert d.tick(10_000.0) == []
    assert d.snapshot(10, True, [], 200.0) == []
    assert d.snapshot(3, False, [4, 5], 300.0) == []
    assert d.cancel(200.0) == []
    assert d.source_status("ended", 10, 10, "", 200.0) == []
    assert d.source_status("failed", 10, 10, "late", 200.0) == []
    assert d.sources(False, False, 200.0) == []
    assert d.phase is Phase.ENDED


# -- LIVE ------------------------------------------------------------------------------------------------------
def test_a_live_job_asks_the_map_every_live_poll_seconds():
    d = Delivery(T, 0.0, live=True)
    assert d.tick(0.0) == [QueryMap()]
    assert d.tick(0.25) == []
    assert d.tick(0.5) == [QueryMap()]
    assert d.tick(0.75) == []
    assert d.tick(290.0) == [QueryMap()]              # no map timeout (live_idle, 300 s, is the bridge's)


def test_a_live_map_completed_with_missing_frames_degrades_the_job_without_a_resend():
    d = Delivery(T, 0.0, live=True)
    assert d.failed(7, ERR, 0.5) is True
    for now in (1.0, 10.0, 100.0):
        assert d.snapshot(30, False, [4, 5], now) == []
    assert d.snapshot(38, True, [4, 5], 200.0) == [End(JobState.DEGRADED, (
        "3 frames are not in the map: 1 failed in fusion (seqs 7; first error: fusion: depth image is empty); "
        f"2 lost on the way and not recovered {LIVE_AFTER} (seqs 4-5)"))]
    assert (d.rounds, d.frames_resent, d.missing_seqs, d.frames_integrated) == (0, 0, {4, 5}, 38)


def test_a_live_map_complete_without_naming_missing_frames_completes_the_job():
    d = Delivery(T, 0.0, live=True)
    assert d.snapshot(12, True, None, 3.0) == [COMPLETED]
    assert d.missing_unknown == 0


def test_a_live_jobs_end_of_stream_from_its_bridge_goes_to_the_mapper_with_the_failed_seqs_skipped():
    d = live()
    for seq in (0, 1, 3):
        d.fused(seq, 1.1)
    d.failed(2, ERR, 1.1)
    assert d.frames_total is None                     # a live job's total: unknown until its end-of-stream
    assert d.bridge_end(5, 1.2) == [eos(5, 2)]
    assert d.frames_sent == d.frames_total == 5 and d.phase is Phase.LIVE
    # the mapper knows it (it names what is missing): no end-of-stream again, whatever the time
    assert d.snapshot(3, False, [4], 9.0) == []
    # a mapper that restarted knows no end-of-stream (missing None): it gets it again, but not more
    # often than eos_interval (each one restarts its grace clock)
    assert d.snapshot(3, False, None, 2.0) == []
    assert d.snapshot(3, False, None, 9.5) == [eos(5, 2)]
    assert d.snapshot(3, False, None, 10.0) == []
    assert d.snapshot(4, True, [], 20.0)[0].state is JobState.DEGRADED        # seq 2 failed in fusion


def test_a_bridges_end_of_stream_short_of_the_frames_fused_is_refused():
    """Issue 30: an end-of-stream announcing fewer frames than have been fused would complete a
    truncated map; the delivery refuses it and stays as it was."""
    d = live()
    for seq in range(6):
        d.fused(seq, 1.1)
    with pytest.raises(EndOfStreamRefused, match="it announces 3 frames, but seq 5 has already been fused"):
        d.bridge_end(3, 1.2)
    assert d.frames_sent == 0 and d.frames_total is None and d.last_eos is None and d.phase is Phase.LIVE
    assert d.bridge_end(6, 1.3) == [eos(6)] and d.frames_total == 6
    with pytest.raises(EndOfStreamRefused, match="the job is mapping, not live"):
        in_mapping(total=5).bridge_end(5, 1.0)


# -- skipped frames (fusion's keyframe policy, a live job's lag bound) ------------------------------------------
def test_skipped_frames_are_done_with_skipped_at_the_end_of_stream_and_complete_the_job():
    d = started()
    d.source_status("streaming", 6, 6, "", 0.25)
    for q in (0, 3, 5):
        assert d.fused(q, 0.5) is True
    for q, why in ((1, "keyframe"), (2, "keyframe"), (4, "lag")):
        assert d.skipped(q, why, 0.5) is True
    assert d.skipped(4, "lag", 0.6) is False and d.failed(2, ERR, 0.6) is False   # heard of already
    assert (len(d.skipped_seqs), d.skipped_lag) == (3, 1)
    # every frame sent is fused or skipped: no wait for the quiet time
    assert d.source_status("ended", 6, 6, "", 1.0) == [eos(6, 1, 2, 4), QueryMap()]
    assert d.snapshot(3, False, [], 1.5) == []               # the mapper does not name them missing
    assert d.snapshot(3, True, [], 2.0) == [COMPLETED]
    assert (d.frames_integrated, d.missing_seqs, d.missing_unknown) == (3, set(), 0)


def test_skipped_frames_are_never_resent():
    d = Delivery(Timing(resend_wait=1.0), 0.0, source_instance=SOURCE)
    d.source_status("streaming", 5, 5, "", 0.25)
    for q in range(5):
        d.fused(q, 0.5) if q < 2 else d.skipped(q, "keyframe", 0.5)
    assert d.source_status("ended", 5, 5, "", 1.0) == [eos(5, 2, 3, 4), QueryMap()]
    assert d.snapshot(2, False, [3, 4], 5.0) == []            # a mapper that names them still: not lost
    assert d.snapshot(2, True, [3, 4], 6.0) == [COMPLETED] and d.missing_seqs == set()


def test_a_live_job_tells_the_mapper_again_of_frames_skipped_after_its_end_of_stream():
    d = live()
    d.fused(0, 1.1)
    d.skipped(1, "lag", 1.1)
    assert d.bridge_end(4, 1.2) == [eos(4, 1)]
    assert d.snapshot(1, False, [2, 3], 1.3) == []
    d.fused(2, 1.4)
    d.skipped(3, "lag", 1.4)                                  # skipped after the end-of-stream went out
    assert d.snapshot(2, False, [3], 1.5) == [eos(4, 1, 3)]
    assert d.snapshot(2, False, [], 1.6) == []
    assert d.snapshot(2, True, [], 1.7) == [COMPLETED] and d.skipped_lag == 2


# -- the verdict ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("args,verdict", [
    ((10, 10, set(), set(), 0, None, 3), (JobState.COMPLETED, None)),
    ((30, 27, {3}, {7, 8}, 0, "fusion: x", 3), (JobState.DEGRADED, (
        "3 of 30 frames are not in the map: 1 failed in fusion (seqs 3; first error: fusion: x); "
        "2 lost on the way and not recovered after 3 re-send rounds (seqs 7-8)"))),
    ((30, 0, set(range(30)), set(), 0, "fusion: x", 0), (JobState.FAILED, (
        "fusion failed every frame (30 of 30; seqs 0-29): first error: fusion: x"))),
    ((10, 0, {1}, {2}, 0, "fusion: x", 1), (JobState.FAILED, (
        "no frame reached the map: 2 of 10 frames are missing: 1 failed in fusion (seqs 1; first error: fusion: x); "
        "1 lost on the way and not recovered after 1 re-send round (seqs 2)"))),
    ((10, 0, {1}, set(), 2, "fusion: x", 1), (JobState.FAILED, (
        "no frame reached the map: 3 of 10 frames are missing: 1 failed in fusion (seqs 1; first error: fusion: x); "
        "2 lost on the way (the mapper does not say which)"))),
    ((10, 8, set(), set(), 2, None, 0), (JobState.DEGRADED, (
        "2 of 10 frames are not in the map: 2 lost on the way (the mapper does not say which)"))),
    ((0, 5, set(), {6}, 0, None, None), (JobState.DEGRADED, (
        f"1 frames are not in the map: 1 lost on the way and not recovered {LIVE_AFTER} (seqs 6)"))),
])
def test_the_verdict_and_its_words(args, verdict):
    assert delivery_verdict(*args) == verdict


# -- random event sequences: the invariants ----------------------------------------------------------------------
SOURCE_STATES = ("opening", "streaming", "streaming", "ended", "ended", "failed", "cancelled")


def _random_event(d: Delivery, rng: random.Random, total: int, now: float):
    """One random event at ``now``: (its name, what it returned)."""
    kind = rng.choices(["tick", "status", "sources", "fused", "failed", "snapshot", "cancel", "unaware", "skipped"],
                       weights=[30, 8, 4, 20, 5, 30, 1, 3, 6])[0]
    if kind == "tick":
        return kind, d.tick(now)
    if kind == "unaware":
        return kind, d.source_unaware(now)
    if kind == "status":
        state = rng.choice(SOURCE_STATES)
        return kind, d.source_status(state, rng.randint(0, total), rng.choice([total, total, None]),
                                     rng.choice(["", "boom"]), now)
    if kind == "sources":
        return kind, d.sources(rng.random() < 0.6, rng.random() < 0.8, now)
    if kind == "fused":
        return kind, d.fused(rng.randrange(max(total, 1)), now)
    if kind == "failed":
        return kind, d.failed(rng.randrange(max(total, 1)), f"fusion: error {rng.randint(0, 9)}", now)
    if kind == "skipped":
        return kind, d.skipped(rng.randrange(max(total, 1)), rng.choice(["keyframe", "lag"]), now)
    if kind == "snapshot":
        missing = None if rng.random() < 0.3 else sorted(rng.sample(range(max(total, 1)), rng.randint(0, min(total, 4))))
        return kind, d.snapshot(rng.randint(0, total), rng.random() < 0.12, missing, now)
    return kind, d.cancel(now)


def test_random_event_sequences_keep_the_invariants():
    seen = Counter()
    for seed in range(400):
        rng = random.Random(seed)
        timing = Timing(stall_timeout=rng.choice([1.0, 120.0]), map_timeout=rng.choice([8.0, 60.0]),
                        eos_interval=2.0, resend_rounds=rng.randint(0, 3), resend_wait=rng.choice([0.5, 3.0]),
                        source_lost=rng.choice([4.0, 15.0]), source_poll=2.0, live_poll=0.5)
        total = rng.randint(0, 12)
        d = Delivery(timing, 0.0, live=rng.random() < 0.2, source_instance="source-1")
        now, ends, resent = 0.0, 0, 0
        for _ in range(rng.randint(1, 120)):
            now += rng.choice([0.0, 0.25, 0.5, 1.0, 2.0, 3.0, 5.0])
            was_ended = d.ended
            kind, out = _random_event(d, rng, total, now)
            where = f"seed {seed}, {kind} at {now}"
            if isinstance(out, bool):
                out = []
            assert not (was_ended and out), f"{where}: {out} after the end"
            for i, action in enumerate(out):
                seen[type(action).__name__] += 1
                if isinstance(action, End):
                    ends += 1
                    seen[action.state.value] += 1
                    assert i == len(out) - 1, f"{where}: {out} goes on after its End"
                    assert action.state.ended
                if isinstance(action, PublishEndOfStream):
                    assert list(action.skip) == sorted(set(action.skip)), where
                    assert set(action.skip) <= d.failed_seqs | d.given_up | d.skipped_seqs, where
                if isinstance(action, Resend):
                    assert not d.live, where
                    assert action.seqs == () or action.unsent == (), where
                    assert not set(action.seqs + action.unsent) & (d.failed_seqs | d.given_up | d.skipped_seqs), where
                    resent += len(action.seqs)
            assert ends <= 1, f"{where}: a second End"
            assert d.ended is (ends == 1), where
            assert not d.fused_seqs & d.failed_seqs and not d.skipped_seqs & (d.fused_seqs | d.failed_seqs), where
            assert d.frames_resent == resent, where
    # the sequences reach every action and every end state, so the invariants were put to the test
    assert set(seen) >= {"PublishEndOfStream", "Resend", "GiveUp", "PublishCancel", "PollSource", "QueryMap",
                         "TakeOver", "End", "completed", "degraded", "failed", "cancelled"}, seen


# -- a live job nobody feeds (issue 30) ---------------------------------------------------------------
def test_a_live_job_with_no_frame_for_live_idle_seconds_ends_failed_saying_why():
    t = Timing(live_idle=10.0)
    d = Delivery(t, 0.0, live=True)
    assert d.tick(9.5) == [QueryMap()] and d.phase is Phase.LIVE
    assert d.fused(0, 9.6) is True                          # a frame: the idle clock starts again
    assert d.tick(19.5) == [QueryMap()]
    assert d.tick(19.7) == [End(JobState.FAILED, LIVE_IDLE)]
    assert d.ended and d.tick(30.0) == []


def test_live_idle_zero_never_ends_a_live_job():
    d = Delivery(Timing(live_idle=0.0), 0.0, live=True)
    assert d.tick(10_000.0) == [QueryMap()] and d.phase is Phase.LIVE


# -- a verdict from counts (issue 30, failure 1) ------------------------------------------------------
EARLY = "not integrated, though the map is complete (completed early: an end-of-stream announced fewer frames than were sent)"


def test_a_map_completed_with_fewer_frames_than_were_sent_never_completes_the_job():
    """A forged end-of-stream (frames=3 while 20 stream) has the mapper complete the map early,
    with nothing `missing` by its count: the verdict counts integrated against sent itself."""
    d = in_mapping(total=20, fused=[q for q in range(20) if q != 5], failed=(5,))
    assert d.snapshot(13, True, [], 1.5) == [End(JobState.DEGRADED, (
        f"7 of 20 frames are not in the map: 1 failed in fusion (seqs 5; first error: {ERR}); 6 {EARLY}"))]
    assert (d.frames_integrated, d.missing_unknown, d.missing_seqs) == (13, 6, set())


def test_a_complete_map_with_every_frame_but_the_failed_ones_is_judged_by_the_count():
    d = in_mapping(total=20, fused=[q for q in range(20) if q != 5], failed=(5,))
    assert d.snapshot(19, True, [], 1.5) == [End(JobState.DEGRADED, (
        f"1 of 20 frames are not in the map: 1 failed in fusion (seqs 5; first error: {ERR})"))]
    d = in_mapping(total=20)
    assert d.snapshot(20, True, [], 1.5) == [COMPLETED]
