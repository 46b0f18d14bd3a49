"""The hand-over on its own (:class:`~po4ao.control.supervisor.HandOver`): who may drive, when a probation is
passed or failed, the hold-off that doubles with each further trip of a version once the hand-over was earned."""

from po4ao.config import SupervisorConfig
from po4ao.control.supervisor import ACCEPTED, FALLBACK, PROBATION, HandOver


def _probation(hand, version, frame, power, ref=1.0):
    """Start a probation at ``frame`` and drive it at ``power`` for its length; the frame after it."""
    hand.start_probation(version, frame, FALLBACK, ref)
    for i in range(hand.cfg.probation_frames):
        hand.track(power, ref)
        failed = hand.probation_step(power, ref, frame + i, version)
        if failed is not None:
            hand.trip(frame + i, failed, version)  # as the supervisor does
            return frame + i + 1
    return frame + hand.cfg.probation_frames


def test_a_failed_probation_waits_for_a_new_version():
    cfg = SupervisorConfig(probation_frames=20, probation_ratio=1.1, holdoff_frames=50)
    hand = HandOver(cfg, [])
    assert not hand.may_try(0)  # nothing offered yet
    hand.offer(1, 0, None)
    assert hand.may_try(0) and hand.mode == FALLBACK
    end = _probation(hand, 1, 0, power=1.5)  # 1.5x the level, the bound 1.1x
    assert hand.mode == FALLBACK and [t.reason for t in hand.trips] == ["probation (1.50x the integrator's power)"]
    assert hand.trips[0].mode == PROBATION and end == 20
    assert not any(hand.may_try(f) for f in (end, end + 10_000))  # never earned: only a new version may try
    hand.offer(2, end, 1.0)
    assert hand.may_try(end)


def test_once_earned_a_tripped_version_comes_back_after_a_hold_off_that_doubles():
    cfg = SupervisorConfig(probation_frames=20, probation_ratio=1.1, holdoff_frames=50)
    events: list[tuple[int, str]] = []
    hand = HandOver(cfg, events)
    hand.offer(1, 0, 1.0)
    _probation(hand, 1, 0, power=0.5)
    assert hand.mode == ACCEPTED and hand.accepted_once
    hand.trip(100, "residual spike", 1)
    assert not hand.may_try(149) and hand.may_try(150)  # 50 frames
    hand.start_probation(1, 150, FALLBACK, 1.0)
    hand.trip(151, "residual spike", 1)
    assert not hand.may_try(250) and hand.may_try(251)  # then 100
    hand.trip(251, "residual spike", 1)
    assert not hand.may_try(450) and hand.may_try(451)  # then 200
    hand.offer(2, 300, None)  # a new version: may try at once, its trips counted from none
    assert hand.may_try(300) and hand.trip_count == 0
    hand.reset()  # a new run: the fallback drives, the versions and the hand-over earned are kept
    assert hand.mode == FALLBACK and hand.accepted_once and hand.offered == 2 and len(hand.trips) == 3
    assert [e for _, e in events][:2] == ["probation of policy v1 (from fallback)",
                                          "policy v1 accepted (0.50x the integrator's power)"]


def test_the_running_mean_starts_at_the_level_and_caps_a_spike():
    cfg = SupervisorConfig(ema_frames=10, spike_ratio=5.0)
    hand = HandOver(cfg, [])
    hand.start_probation(1, 0, FALLBACK, 2.0)
    assert hand.ema == 2.0
    hand.track(1e9, 2.0)  # a spike counts as spike_ratio times the level
    assert abs(hand.ema - (2.0 + (10.0 - 2.0) / 10)) < 1e-12
