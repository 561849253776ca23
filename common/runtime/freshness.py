"""Only fresh, unique commands: the stamp check every command, goal and e-stop goes through, and
the per-sender memory of command ids that turns a repeated id into a refusal.

moveit_servo and Nav2 drop commands older than a timeout; a command from the future is as wrong
(a sender's clock ahead of the robot's, or a replayed sample with a forged stamp), so both limits
are checked and both are named in the refusal.
"""

from __future__ import annotations

from collections import OrderedDict

from common.errors import MobigraspError

MAX_FUTURE_S = 0.1
"""How far ahead of the receiver's clock a stamp may be: clocks on one machine (or the twin's
clock and a service extrapolating it) agree to within a few ms; more is a wrong clock or a forgery."""


class StaleCommand(MobigraspError, ValueError):
    """A command or goal whose stamp is too old or too far in the future."""


class DuplicateCommand(MobigraspError, ValueError):
    """A command id this sender has used already."""


def stamp_problem(stamp_ns: int, now_ns: int, max_age_s: float, max_future_s: float = MAX_FUTURE_S, what: str = "command") -> str | None:
    """Why a ``stamp_ns`` is not fresh at ``now_ns`` (both on the robot clock), or None."""
    age_s = (now_ns - stamp_ns) / 1e9
    limits = f"(max age {max_age_s:g} s, at most {max_future_s:g} s in the future)"
    if age_s > max_age_s:
        return f"stale {what}: {age_s:.3f} s old {limits}"
    if -age_s > max_future_s:
        return f"{what} from the future: stamped {-age_s:.3f} s ahead of this clock {limits}"
    return None


def check_fresh(stamp_ns: int, now_ns: int, max_age_s: float, max_future_s: float = MAX_FUTURE_S, what: str = "command") -> None:
    """Raise :class:`StaleCommand` naming both limits when ``stamp_ns`` is not fresh."""
    problem = stamp_problem(stamp_ns, now_ns, max_age_s, max_future_s, what)
    if problem is not None:
        raise StaleCommand(problem)


class RecentIds:
    """The last ``per_sender`` command ids of each of the last ``senders`` senders. ``check``
    raises :class:`DuplicateCommand` for an id seen before from the same sender, else remembers it.
    Bounded, so a sender flooding fresh ids cannot grow it; an id that old is refused by its
    stamp anyway (the window outlives every command's max age at the rates commands come)."""

    def __init__(self, per_sender: int = 512, senders: int = 64) -> None:
        self._per_sender = per_sender
        self._senders = senders
        self._seen: OrderedDict[str, OrderedDict[str, None]] = OrderedDict()

    def check(self, sender: str, command_id: str) -> None:
        ids = self._seen.get(sender)
        if ids is None:
            ids = self._seen[sender] = OrderedDict()
            if len(self._seen) > self._senders:
                self._seen.popitem(last=False)
        else:
            self._seen.move_to_end(sender)
        if command_id in ids:
            raise DuplicateCommand(f"command id {command_id!r} from {sender or 'an unnamed sender'!r} was used already")
        ids[command_id] = None
        if len(ids) > self._per_sender:
            ids.popitem(last=False)
