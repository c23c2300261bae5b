"""The daemon's state machine, its command rules and the per-truss bookkeeping, alone (no I/O)."""

from __future__ import annotations

import pytest

from harvestd.outcomes import MATCH_RADIUS_M, Outcome, Summary, TargetBook
from harvestd.states import (
    ALLOWED,
    HARVESTING,
    CommandContext,
    Snapshot,
    State,
    StateMachine,
    TransitionError,
    Verb,
    allowed,
    decide,
)

# --- transitions ----------------------------------------------------------------------------------------


def test_a_whole_pick_and_the_next_truss_follow_the_table():
    changes: list[tuple[State, State]] = []
    machine = StateMachine(lambda old, new: changes.append((old.state, new.state)))
    path = [
        State.PERCEIVING,
        State.PLANNING,
        State.APPROACHING,
        State.CUTTING,
        State.RETRACTING,
        State.PLACING,
        State.PERCEIVING,  # the next truss, from the place pose
        State.HOMING,  # none left
        State.IDLE,
    ]
    for state in path:
        machine.enter(state)
    assert [new for _, new in changes] == path


@pytest.mark.parametrize(
    ("source", "target"),
    [
        (State.IDLE, State.APPROACHING),  # never move without a plan
        (State.PERCEIVING, State.CUTTING),
        (State.CUTTING, State.PAUSED),  # a pause lets the segment with the truss finish
        (State.RETRACTING, State.HOMING),
        (State.FAULT, State.IDLE),  # out of a fault only through homing
        (State.FAULT, State.PERCEIVING),
        (State.HOMING, State.APPROACHING),
    ],
)
def test_forbidden_changes_raise(source, target):
    machine = StateMachine()
    machine._snapshot = Snapshot(source, fault="x" if source is State.FAULT else None)
    with pytest.raises(TransitionError, match=f"{source} -> {target}"):
        machine.enter(target)
    assert machine.state is source


def test_every_state_may_fault_and_a_fault_carries_its_reason():
    for state in State:
        assert allowed(state, State.FAULT)
    machine = StateMachine()
    with pytest.raises(TransitionError, match="reason"):
        machine.enter(State.FAULT)
    machine.enter(State.FAULT, fault="connection_lost: controller closed the connection")
    assert machine.snapshot.fault.startswith("connection_lost")
    with pytest.raises(TransitionError, match="reason"):
        machine.enter(State.HOMING, fault="still")
    machine.enter(State.HOMING)
    assert machine.snapshot.fault is None


def test_the_table_is_closed_and_every_state_is_reachable_from_idle():
    assert set(ALLOWED) == set(State)
    reached, frontier = {State.IDLE}, [State.IDLE]
    while frontier:
        for target in ALLOWED[frontier.pop()] | {State.FAULT}:
            if target not in reached:
                reached.add(target)
                frontier.append(target)
    assert reached == set(State)


def test_only_real_changes_are_reported():
    changes: list[Snapshot] = []
    machine = StateMachine(lambda old, new: changes.append(new))
    machine.enter(State.PERCEIVING)
    machine.enter(State.PERCEIVING)
    machine.enter(State.PLANNING)
    machine.enter(State.APPROACHING, phase="approach")
    machine.set_phase("approach")
    assert [c.state for c in changes] == [State.PERCEIVING, State.PLANNING, State.APPROACHING]
    assert changes[-1].phase == "approach"


def test_a_held_truss_stays_in_the_snapshot_through_every_change_until_released():
    changes: list[Snapshot] = []
    machine = StateMachine(lambda old, new: changes.append(new))
    machine._snapshot = Snapshot(State.APPROACHING, phase="approach")
    machine.enter(State.CUTTING, phase="cut")
    machine.set_held(True)
    machine.enter(State.RETRACTING, phase="retract")
    machine.enter(State.FAULT, fault="no_reply: silent")
    machine.enter(State.HOMING, phase="recovery")
    machine.enter(State.PLACING, phase="place")  # the recovery finishes its way out to the bin
    machine.set_held(False)
    machine.set_held(False)
    assert [(c.state, c.held) for c in changes] == [
        (State.CUTTING, False),
        (State.CUTTING, True),
        (State.RETRACTING, True),
        (State.FAULT, True),
        (State.HOMING, True),
        (State.PLACING, True),
        (State.PLACING, False),
    ]
    assert changes[1].phase == "cut" and changes[3].fault == "no_reply: silent"


@pytest.mark.parametrize(
    ("source", "target"),
    [
        (State.IDLE, State.PLACING),  # a truss found in the gripper at start-up: from home to the bin
        (State.IDLE, State.RETRACTING),  # one a stop left in the gripper mid-recovery: the rest of its way out
        (State.HOMING, State.RETRACTING),  # a recovery finishing the way out of the pick a fault stopped
        (State.HOMING, State.PLACING),
    ],
)
def test_a_held_truss_goes_to_the_bin_before_anything_else(source, target):
    assert allowed(source, target)


# --- commands -------------------------------------------------------------------------------------------


def test_start_from_idle_leads_to_perceiving_and_is_refused_elsewhere():
    assert decide(Verb.START, CommandContext(State.IDLE)).leads_to is State.PERCEIVING
    assert decide(Verb.START, CommandContext(State.PLANNING)).reason == "start: already harvesting"
    assert decide(Verb.START, CommandContext(State.PAUSED)).reason == "start: paused; use resume or stop"
    faulted = decide(Verb.START, CommandContext(State.FAULT, fault="no_reply: silent"))
    assert faulted.reason == "start: in fault (no_reply: silent); use resume or home"


def test_resume_when_not_paused_is_refused_with_its_reason():
    for state in (State.IDLE, State.PERCEIVING, State.APPROACHING, State.HOMING):
        decision = decide(Verb.RESUME, CommandContext(state))
        assert not decision.accepted and decision.reason == "resume: not paused"


def test_resume_goes_back_to_where_the_pause_stopped():
    decision = decide(Verb.RESUME, CommandContext(State.PAUSED, resume_state=State.PLANNING))
    assert decision.accepted and decision.leads_to is State.PLANNING


def test_resume_calls_off_a_pause_that_has_not_taken_effect():
    decision = decide(Verb.RESUME, CommandContext(State.RETRACTING, pause_pending=True))
    assert decision.accepted and decision.leads_to is State.RETRACTING


def test_pause_is_accepted_while_harvesting_once():
    for state in HARVESTING:
        assert decide(Verb.PAUSE, CommandContext(state)).leads_to is State.PAUSED
    assert decide(Verb.PAUSE, CommandContext(State.CUTTING, pause_pending=True)).reason == "pause: already paused"
    assert decide(Verb.PAUSE, CommandContext(State.PAUSED)).reason == "pause: already paused"
    assert decide(Verb.PAUSE, CommandContext(State.IDLE)).reason == "pause: not harvesting"


def test_stop_ends_harvesting_and_homing_but_not_a_fault():
    for state in (*HARVESTING, State.PAUSED, State.HOMING):
        assert decide(Verb.STOP, CommandContext(state)).leads_to is State.IDLE
    assert decide(Verb.STOP, CommandContext(State.IDLE)).reason == "stop: not harvesting"
    assert "in fault" in decide(Verb.STOP, CommandContext(State.FAULT, fault="f")).reason


def test_home_and_resume_recover_a_fault_only_once_the_controller_is_back():
    lost = CommandContext(State.FAULT, fault="connection_lost: gone", controller_connected=False)
    for verb in (Verb.HOME, Verb.RESUME):
        decision = decide(verb, lost)
        assert not decision.accepted
        assert decision.reason == f"{verb}: in fault (connection_lost: gone) and the controller is not connected yet"
        back = CommandContext(State.FAULT, fault="connection_lost: gone", controller_connected=True)
        assert decide(verb, back).leads_to is State.HOMING


def test_home_while_harvesting_asks_to_stop_first():
    assert (
        decide(Verb.HOME, CommandContext(State.APPROACHING)).reason
        == "home: harvesting (approaching); stop or pause first"
    )
    assert decide(Verb.HOME, CommandContext(State.IDLE)).leads_to is State.HOMING
    assert decide(Verb.HOME, CommandContext(State.HOMING)).reason == "home: already homing"


def test_start_and_home_with_a_truss_held_carry_it_to_the_bin_first():
    for verb in (Verb.START, Verb.HOME):
        assert decide(verb, CommandContext(State.IDLE, holding=True)).leads_to is State.PLACING
    assert decide(Verb.HOME, CommandContext(State.PAUSED, holding=True)).leads_to is State.PLACING
    back = CommandContext(State.FAULT, fault="no_reply: silent", holding=True)
    for verb in (Verb.RESUME, Verb.HOME):  # the recovery comes first; its way out goes on from there
        assert decide(verb, back).leads_to is State.HOMING


def test_a_stop_that_waits_for_the_truss_in_hand_refuses_every_command_meanwhile():
    for state in (State.RETRACTING, State.PLACING, State.PERCEIVING):
        waiting = CommandContext(state, stop_pending=True, holding=state is not State.PERCEIVING)
        for verb in Verb:
            decision = decide(verb, waiting)
            assert not decision.accepted
            assert decision.reason == f"{verb}: stopping once the truss in the gripper is in the bin"


# --- outcomes and retries -------------------------------------------------------------------------------

A = (0.10, -0.55, 0.20)
A_AGAIN = (0.10 + MATCH_RADIUS_M / 2, -0.55, 0.20)  # the same truss, perceived again
B = (0.10 + 3 * MATCH_RADIUS_M, -0.55, 0.20)


def test_a_picked_truss_is_final_and_remembered():
    book = TargetBook(max_retries=1)
    result = book.record(A, Outcome.PICKED, cycle_time_s=5.4, plan_time_s=0.012)
    assert result is not None and result.ok and result.number == 1
    assert result.line() == "truss 1: picked in 5.4 s (plan 12 ms)"
    assert book.is_closed(A_AGAIN) and not book.is_closed(B)
    assert book.open_targets([A_AGAIN, B]) == [1]


def test_a_planner_refusal_is_final_at_once():
    book = TargetBook(max_retries=3)
    result = book.record(A, Outcome.UNREACHABLE, plan_time_s=0.004, reason="W_U: no IK solution for any yaw")
    assert result is not None and result.attempts == 1
    assert result.line() == "truss 1: unreachable (W_U: no IK solution for any yaw)"
    assert book.is_closed(A)


def test_a_failed_cut_is_retried_up_to_max_retries_then_final():
    book = TargetBook(max_retries=2)
    assert book.record(A, Outcome.CUT_FAILED, cycle_time_s=5.0) is None
    assert not book.last_chance(A_AGAIN)
    assert book.record(A_AGAIN, Outcome.CUT_FAILED, cycle_time_s=5.0) is None
    assert book.last_chance(A)
    result = book.record(A, Outcome.CUT_FAILED, cycle_time_s=5.0, reason="the truss is still there")
    assert result is not None and result.outcome is Outcome.CUT_FAILED and result.attempts == 3
    assert result.cycle_time_s == pytest.approx(15.0)
    assert result.line() == "truss 1: cut failed after 3 attempts (the truss is still there)"
    with pytest.raises(ValueError, match="already ended"):
        book.record(A, Outcome.PICKED)


def test_a_retry_that_succeeds_counts_the_time_of_every_attempt():
    book = TargetBook(max_retries=1)
    assert book.record(A, Outcome.FAULT, cycle_time_s=2.0, reason="no_reply") is None
    result = book.record(A_AGAIN, Outcome.PICKED, cycle_time_s=5.0, plan_time_s=0.01)
    assert result is not None and result.ok and result.attempts == 2 and result.cycle_time_s == pytest.approx(7.0)


def test_no_retries_means_the_first_failure_is_final():
    book = TargetBook(max_retries=0)
    result = book.record(B, Outcome.FAULT, reason="connection_lost")
    assert result is not None and result.outcome is Outcome.FAULT


def test_the_summary_counts_picks_attempts_and_the_median_cycle_time():
    book = TargetBook(max_retries=0)
    book.record(A, Outcome.PICKED, cycle_time_s=5.0)
    book.record(B, Outcome.NO_FEASIBLE_SUBSPACE, reason="W_C")
    book.record((0.3, -0.5, 0.1), Outcome.PICKED, cycle_time_s=6.0)
    summary = Summary.of(book.results, faults=1)
    assert (summary.picked, summary.attempted, summary.faults) == (2, 3, 1)
    assert summary.median_cycle_time_s == pytest.approx(5.5)
    assert summary.line() == "summary: picked 2 / 3 attempted, median cycle time 5.5 s, faults 1"


def test_a_held_truss_is_final_at_once_and_never_tried_again():
    book = TargetBook(max_retries=3)
    result = book.record(A, Outcome.HELD, cycle_time_s=3.1, plan_time_s=0.02, reason="in the gripper when stopped")
    assert result is not None and not result.ok and result.attempts == 1
    assert result.line() == "truss 1: held (in the gripper when stopped)"
    assert book.is_closed(A_AGAIN)


def test_a_truss_found_in_the_gripper_is_reported_without_a_pick_point_or_a_target():
    book = TargetBook(max_retries=1)
    found = book.record_unlocated(Outcome.PICKED, "found in the gripper at start-up, so no look can confirm it")
    assert found.ok and found.point is None and found.number == 1
    assert found.line() == "truss 1: picked; found in the gripper at start-up, so no look can confirm it"
    assert book.open_targets([A]) == [0]  # it closes no perceived truss
    assert Summary.of(book.results, faults=0).line().startswith("summary: picked 1 / 1 attempted")


def test_a_pick_no_look_confirmed_says_why_after_its_timing():
    book = TargetBook(max_retries=1)
    result = book.record(A, Outcome.PICKED, cycle_time_s=5.4, plan_time_s=0.012, reason="not seen gone: stopped")
    assert result is not None and result.ok
    assert result.line() == "truss 1: picked in 5.4 s (plan 12 ms); not seen gone: stopped"
