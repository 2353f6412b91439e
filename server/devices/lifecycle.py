"""One device lifecycle, declared once: every driver keeps its state in a ``Lifecycle`` and
reports it as a ``DeviceState``; the transitions are checked here, not in each driver.

Adapted from ros2_control's hardware components, whose ladder is unconfigured → inactive →
active (``on_configure``, ``on_activate``, ``on_deactivate``) with ``on_error`` for a fault.
Here:

- ``disconnected`` → ``connected`` (``linked``: the link is up) → ``ready`` (``configured``:
  the start-up is done) ⇄ ``active`` (``begin`` / ``end``: a move or an acquisition in
  progress). A configured device takes commands at once: there is no separate "inactive but
  configured" step, and ``active`` means "a command is running", which the API and the loop
  want to see.
- ``faulted`` overlays the state the fault came in (ros2_control hands ``on_error`` the
  previous state too): the link and the configuration stay as they are, so a faulted hexapod
  still says whether it is ``connected``, and ``clear`` brings it back to ``ready`` without
  a new start-up (a PI controller keeps its servo, reference and pivot over a reconnect).
- Two causes are kept: a lost link (``lose_link``: named first, never overwritten by a later
  stop, its words updated as the driver learns more) and the first fault otherwise (``fail``;
  a later one does not hide the cause).
- A ``stop`` ends every activity at its own instant and no command begins after it until
  ``clear`` (``check`` and ``begin`` refuse a faulted device, the same words everywhere).

Scanners do not latch faults (a failed acquisition is reported and the next one tried), so
they go ``ready`` → ``active`` → ``ready`` and ``disconnected`` once closed.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import itertools
import threading
from collections.abc import Callable, Iterator

from server.devices.interfaces import DeviceError, DeviceState

__all__ = [
    "STOPPED_BY_OPERATOR",
    "DeviceState",
    "Lifecycle",
    "LifecycleDevice",
    "LifecycleError",
]

#: The fault a stop leaves (its words are part of the API: the console and the tests read it).
STOPPED_BY_OPERATOR = "stopped by operator"


class LifecycleError(RuntimeError):
    """A driver asked for a transition its state does not allow (a bug, not a device error)."""


class Lifecycle:
    """The state of one device, thread-safe. ``ready``: it starts configured with its link
    up (a simulator, a replay); ``device`` names it in a refusal ("hexapod is faulted (…)");
    ``not_ready``: the words for a command before the device is connected and configured;
    ``refuse``: the error class (or factory) a refused command raises."""

    def __init__(
        self,
        *,
        device: str,
        not_ready: str,
        ready: bool = False,
        refuse: Callable[[str], DeviceError] = DeviceError,
    ) -> None:
        self.device = device
        self._not_ready = not_ready
        self._refuse = refuse
        self._lock = threading.Lock()  # guards everything below
        self._linked = ready
        self._configured = ready
        self._active: set[int] = set()
        self._tokens = itertools.count()
        self._lost: str | None = None
        self._lost_since = ""
        self._cause: str | None = None
        self._stop = threading.Event()
        """Set by a stop or a lost link: a waiting move wakes and ends (cleared by ``clear``)."""

    # -- reads ------------------------------------------------------------------------------
    @property
    def state(self) -> DeviceState:
        with self._lock:
            return self._state()

    def _state(self) -> DeviceState:
        if self._lost is not None or self._cause is not None:
            return DeviceState.FAULTED
        if not self._linked:
            return DeviceState.DISCONNECTED
        if not self._configured:
            return DeviceState.CONNECTED
        return DeviceState.ACTIVE if self._active else DeviceState.READY

    @property
    def connected(self) -> bool:
        """The link is up (whatever the fault)."""
        with self._lock:
            return self._linked

    @property
    def fault(self) -> str | None:
        """Why it is faulted: a lost link first, then the first other cause; None when not."""
        with self._lock:
            return "; then ".join(p for p in (self._lost, self._cause) if p) or None

    @property
    def link_fault(self) -> str | None:
        """The lost link and what came of it, since when; None while the link has held."""
        with self._lock:
            return self._lost

    @property
    def stop_requested(self) -> bool:
        """A stop (or a lost link) came since the last ``clear``."""
        return self._stop.is_set()

    def wait_stop(self, timeout_s: float) -> bool:
        """Sleep up to ``timeout_s``, woken by a stop; whether one came."""
        return self._stop.wait(timeout_s)

    # -- the link and the start-up ----------------------------------------------------------
    def linked(self) -> None:
        """The link is up: ``connected``, or ``ready`` again when it was configured over an
        earlier link (a reconnect after a lost link: the controller kept its start-up)."""
        with self._lock:
            self._linked = True

    def unlinked(self, *, forget: bool = False) -> None:
        """The link is down (closed, or lost): ``disconnected``; nothing is in progress any
        more. Faults are kept; so is the configuration unless ``forget`` (closed for good)."""
        with self._lock:
            self._linked = False
            self._active.clear()
            if forget:
                self._configured = False

    def configuring(self) -> None:
        """A start-up begins over the link: back to ``connected`` until ``configured``."""
        with self._lock:
            if not self._linked:
                raise LifecycleError(f"{self.device}: a start-up needs a link")
            self._configured = False

    def configured(self) -> None:
        """The start-up is done: ``ready``, every fault cleared (a start-up halts first)."""
        with self._lock:
            if not self._linked:
                raise LifecycleError(f"{self.device}: configured without a link")
            self._configured = True
            self._clear()

    # -- commands ---------------------------------------------------------------------------
    def check(self) -> None:
        """Refuse a command unless ``ready`` (or ``active``: scanners acquire concurrently):
        a fault first, then a device not connected and configured."""
        with self._lock:
            self._check()

    def _check(self) -> None:
        state = self._state()
        if state is DeviceState.FAULTED:
            fault = "; then ".join(p for p in (self._lost, self._cause) if p)
            raise self._refuse(f"{self.device} is faulted ({fault}); clear_fault() first")
        if state not in (DeviceState.READY, DeviceState.ACTIVE):
            raise self._refuse(self._not_ready)

    def begin(self) -> int:
        """``check``, then ``active`` until ``end`` of the returned token (or a stop)."""
        with self._lock:
            self._check()
            token = next(self._tokens)
            self._active.add(token)
            return token

    def end(self, token: int) -> None:
        """The activity ``token`` is over (nothing if a stop or a lost link ended it)."""
        with self._lock:
            self._active.discard(token)

    @contextlib.contextmanager
    def activity(self) -> Iterator[None]:
        """``begin`` … ``end`` around a command (an acquisition)."""
        token = self.begin()
        try:
            yield
        finally:
            self.end(token)

    # -- faults -----------------------------------------------------------------------------
    def fail(self, words: str, *, replace: bool = False) -> None:
        """``faulted`` by ``words``: the first cause is kept unless ``replace`` (a cause found
        after a stop the driver itself had to send)."""
        with self._lock:
            if replace or self._cause is None:
                self._cause = words

    def stop(self, words: str = STOPPED_BY_OPERATOR) -> None:
        """A stop: every activity ends now, none begins until ``clear``; ``faulted`` by
        ``words`` unless already faulted (the cause is kept)."""
        with self._lock:
            self._stop.set()
            self._active.clear()
            if self._cause is None:
                self._cause = words

    def interrupt(self) -> None:
        """The link was lost: as a stop (every activity ends, a waiting move wakes), before
        the driver knows what to say about it (``lose_link``)."""
        with self._lock:
            self._stop.set()
            self._active.clear()

    def lose_link(self, words: str) -> None:
        """Keep the lost link as the fault named first: the latest ``words`` (each tells the
        whole story), since when it was first lost."""
        with self._lock:
            if self._lost is None:
                self._lost_since = dt.datetime.now(dt.UTC).strftime("%H:%M:%S UTC")
            self._lost = f"{words} (the link was lost at {self._lost_since})"

    def clear(self) -> None:
        """Forget the faults and the stop: back to the state underneath (``ready`` for a
        configured device with its link up). The driver has checked that it may."""
        with self._lock:
            self._clear()

    def _clear(self) -> None:
        self._lost = self._cause = None
        self._stop.clear()


class LifecycleDevice:
    """The ports' state members, read from the driver's one ``Lifecycle`` (``_life``): what
    each driver used to keep in flags of its own (``connected``, ``_fault``, ``_moving``)."""

    _life: Lifecycle

    @property
    def state(self) -> DeviceState:
        """Where it is in its lifecycle (``server.devices.lifecycle``)."""
        return self._life.state

    @property
    def connected(self) -> bool:
        """Whether its link is up (a faulted device may still be connected)."""
        return self._life.connected

    @property
    def fault(self) -> str | None:
        """None unless faulted; else why (a lost link first)."""
        return self._life.fault
