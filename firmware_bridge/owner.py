"""Who may keep the rig pressurised: the sender of the setpoint in force, while its liveliness token lives. Pure.

A setpoint's ``source`` names its sender's liveliness token ``health/<source>``: the name of the
sender's ``ServiceSession`` (``ServicePlant`` takes it from the session), whatever client it is: the
optimizer's job, ``mannequin calibrate``, a lab's own script. The bridge vents the rig

- at once when that token goes away (the sender crashed, or its machine left the network), and
- when the setpoint's source never shows a token within ``grace_s`` of it taking effect. The token and
  the first setpoint of a fresh session travel separately and the token can come second
  (docs/pitfalls.md), so a missing token gets a moment; pressure that nobody present owns is not held.

A source that can never be a token (empty, or not a valid name) is refused at the setpoint, not vented
later: :func:`refusal`.
"""

from __future__ import annotations

from shared.errors import ConfigError
from shared.keys import Keys

OWNER_GRACE_S = 2.0  # a setpoint's owner must show its liveliness token this long after the setpoint took effect


def refusal(source: str, keys: Keys) -> str:
    """Why a setpoint from ``source`` is refused outright ("" if it may be taken)."""
    try:
        keys.health(source)
    except ConfigError:
        return (f"setpoint refused: its `source` {source!r} names no liveliness token; it must be the sender's "
                "session name (health/<source>), because the bridge holds pressure only while the sender that "
                "set it is present")
    return ""


class Owners:
    """Liveliness tokens seen, and the decision to vent for the owner of the setpoint in force.

    ``check`` is called after every token change and every so often between them, with the source of
    the setpoint in force at that moment.
    """

    def __init__(self, grace_s: float = OWNER_GRACE_S):
        self.grace_s = grace_s
        self.present: set[str] = set()
        self._held: str = ""  # the owner whose token was present while its setpoint was in force
        self._waiting: tuple[str, float] | None = None  # (owner in force without a token, since when)

    def token(self, name: str, alive: bool) -> None:
        """A liveliness token of this rig appeared (``alive``) or went away."""
        if alive:
            self.present.add(name)
        else:
            self.present.discard(name)

    def check(self, owner: str, now_s: float) -> str:
        """The reason to vent now, or "": ``owner`` is the source of the setpoint in force ("" for none)."""
        if owner and owner in self.present:
            self._held, self._waiting = owner, None
            return ""
        held, self._held = self._held, ""
        if not owner:
            self._waiting = None
            return ""
        if owner == held:  # present while its setpoint was in force, gone now
            self._waiting = None
            return f"{owner} vanished (its liveliness token went away)"
        if self._waiting is None or self._waiting[0] != owner:
            self._waiting = (owner, now_s)
        if now_s - self._waiting[1] < self.grace_s:
            return ""
        self._waiting = None
        return (f"{owner} has no liveliness token (none within {self.grace_s:g} s of its setpoint): a setpoint "
                "is held only while its sender is present")
