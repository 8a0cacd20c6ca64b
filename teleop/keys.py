"""The demo's emergency-stop keys (``e`` stops both sides, ``c`` clears), read from the demo's terminal.

See :class:`KeyControl`; :mod:`teleop.demo` opens it when stdin is a terminal. The key reader is a thread of
its own under SCHED_FIFO 90 (above the side loops, :data:`teleop.estop.PRIORITY`), and a key press goes out as
``teleop estop`` sends it (:func:`teleop.estop.issue`): a datagram to each side's local stop socket, which the
side's loop polls itself, so neither the demo's other threads nor any Zenoh thread is on the path. Zenoh (a
session opened once, in the background, at the start) is used only for a side not found on this host.
"""

from __future__ import annotations

import os
import sys
import threading
import time


class KeyControl:
    """The demo's emergency-stop keys: ``e`` stops both sides, ``c`` clears. ``send(command_name) -> dict``
    issues one command (:func:`teleop.estop.issue`'s result: ``both``, ``sides`` with each side's ``ack_ms``);
    it runs on a thread of its own (started by the key reader, so with its priority) and the demo's wait loop
    never blocks on it. :meth:`open` returns None when stdin is not a terminal.

    :meth:`start_reader` reads the keys on a thread raised to SCHED_FIFO ``priority`` (``reader_warning`` says
    why not, if it could not be); without it, :meth:`poll` reads them on the caller's thread.

    :meth:`open`'s ``directory``: the sides' socket directory (default as ``teleop estop``'s);
    ``zenoh_fallback``: open a Zenoh session to ``endpoint`` in the background for a side not found on this
    host (the demo's sides always are, once their process binds its socket); ``use_local`` False: Zenoh only."""

    KEYS = {"e": "stop", "E": "stop", "c": "clear", "C": "clear"}

    def __init__(self, send, stdin=None, quiet: bool = False, name: str = "demo", json_lines: bool = False,
                 extra_keys: dict | None = None):
        self._send = send
        #: more keys (the live operator's nudges): key -> function run on a thread of its own at normal priority
        self.extra_keys = dict(extra_keys or {})
        self._stdin = stdin
        self._saved = None
        self.quiet = quiet
        self.name = name
        self.json_lines = json_lines
        self.threads: list[threading.Thread] = []
        self.results: list[dict] = []
        self._closers: list = []
        self._reader: threading.Thread | None = None
        self._closing = threading.Event()
        self.reader_warning: str | None = None
        self.reader_started = threading.Event()
        self.priority: int | None = None
        self._poller = None

    @classmethod
    def open(cls, session: str, endpoint: str, secure: str | None = None, ready_at: float | None = None,
             stdin=None, quiet: bool = False, directory: str | None = None,
             zenoh_fallback: bool = True, name: str = "demo", json_lines: bool = False,
             use_local: bool = True, extra_keys: dict | None = None,
             extra_help: str = "") -> "KeyControl | None":
        stdin = sys.stdin if stdin is None else stdin
        try:
            if not stdin.isatty():
                return None
        except (AttributeError, ValueError, OSError):
            return None
        holder: dict = {}

        def opener():
            from teleop.estop import lower_to_nice
            lower_to_nice()                   # never above the loops (the caller may run at FIFO 90)
            # the message key now (reading a secure directory takes a while), a Zenoh session for a side not on
            # this host in the background: neither is on the local stop path
            try:
                if secure:
                    from link.secure import load
                    holder["extra"], holder["key"] = load(secure, "operator", session, (), (endpoint,))
            except Exception as e:            # reported on the first key press
                holder["error"] = str(e)
                return
            holder["keyed"] = True
            if not zenoh_fallback:
                return
            if ready_at is not None:          # the slave listens by the shared start instant
                time.sleep(max(0.0, ready_at - time.monotonic()))
            try:
                from link.estop import EstopSender
                holder["zenoh"] = EstopSender(session, (endpoint,), key=holder.get("key"),
                                              extra_config=holder.get("extra"))
            except Exception as e:            # the local path works without it
                holder["zenoh_error"] = str(e)

        t = threading.Thread(target=opener, name="estop-open", daemon=True)
        t.start()

        def send(command_name: str) -> dict:
            from teleop.estop import CLEAR, STOP, issue
            issued = time.monotonic()         # the key press, as this thread saw it
            while "keyed" not in holder and "error" not in holder and t.is_alive():
                time.sleep(0.001)             # only until the key file is read (the first second or so)
            if "error" in holder:
                raise RuntimeError(f"no emergency-stop key: {holder['error']}")
            return issue(session, STOP if command_name == "stop" else CLEAR, key=holder.get("key"),
                         directory=directory, use_local=use_local,
                         zenoh=("always" if not use_local else "auto") if zenoh_fallback else "never",
                         zenoh_sender=holder.get("zenoh"), repeat_s=1.0,
                         wait_s=2.0, issued_s=issued, connect=(endpoint,))

        kc = cls(send, stdin, quiet, name, json_lines, extra_keys)
        kc._closers.append(lambda: (t.join(timeout=5), holder.get("zenoh") and holder["zenoh"].close()))
        kc.single_keys()
        kc.start_reader()
        if not quiet:
            print(f"{name}: press e for an emergency stop of both sides, c to clear it{extra_help}", flush=True)
        if kc.reader_warning:
            print(f"{name}: warning: {kc.reader_warning}", file=sys.stderr, flush=True)
        return kc

    def single_keys(self) -> None:
        """Put the terminal in cbreak mode (each key press readable at once, no echo; Ctrl-C still interrupts);
        :meth:`close` restores it."""
        try:
            import termios
            import tty
            fd = self._stdin.fileno()
            self._saved = (fd, termios.tcgetattr(fd))
            tty.setcbreak(fd)
        except Exception:
            self._saved = None

    def start_reader(self, priority: int | None = None) -> None:
        """Read the keys on a thread of their own under SCHED_FIFO ``priority`` (default
        :data:`teleop.estop.PRIORITY`); the threads it starts for each command inherit it."""
        from teleop.estop import PRIORITY, raise_priority
        prio = self.priority = PRIORITY if priority is None else priority

        def reader():
            self.reader_warning = raise_priority(prio)
            self.reader_started.set()
            while not self._closing.is_set():
                if self._read_one(0.1) is False:
                    break

        self._reader = threading.Thread(target=reader, name="estop-keys", daemon=True)
        self._reader.start()
        self.reader_started.wait(2.0)

    def handle(self, ch: str) -> str | None:
        """One key: start sending its command (if it has one) and return the command's name."""
        if ch in self.extra_keys:
            fn = self.extra_keys[ch]

            def run_extra():
                from teleop.estop import lower_to_nice
                lower_to_nice()               # never at the key reader's real-time priority
                try:
                    fn()
                except Exception as e:        # a nudge that did not arrive is said, never fatal
                    if not self.quiet:
                        print(f"{self.name}: key {ch!r} failed: {e}", flush=True)
            th = threading.Thread(target=run_extra, name="key-extra", daemon=True)
            th.start()
            self.threads.append(th)
            return "extra"
        what = self.KEYS.get(ch)
        if what is None:
            return None

        def run():
            try:
                res = self._send(what)
                self.results.append(res)
                msg = _describe(res)
            except Exception as e:
                msg = f"failed: {e}"
                self.results.append({"command": what, "error": str(e)})
            if self.json_lines:
                import json
                print(json.dumps(self.results[-1]), flush=True)
            elif not self.quiet:
                print(f"{self.name}: emergency {what} {msg}", flush=True)

        th = threading.Thread(target=run, name=f"estop-{what}", daemon=True)
        th.start()
        self.threads.append(th)
        return what

    def _read_one(self, timeout_s: float) -> bool | None:
        """Wait up to ``timeout_s`` for a key and handle it; False at the end of input."""
        import select
        try:
            ready, _, _ = select.select([self._stdin], [], [], timeout_s)
        except (OSError, ValueError):
            return False
        if not ready:
            return None
        try:
            ch = os.read(self._stdin.fileno(), 1).decode(errors="replace")
        except OSError:
            return False
        if not ch or ch == "\x04":
            return False                      # end of input (or Ctrl-D, a plain key in cbreak mode): stop reading
        self.handle(ch)
        return True

    def poll(self, timeout_s: float) -> None:
        """The demo's wait loop calls this: it waits ``timeout_s``; without the reader thread it reads a key
        press itself meanwhile.

        With the reader thread, the first call also raises the calling thread to the reader's priority until
        :meth:`close` (which gives it back): the wait loop then never holds the interpreter's lock while the
        load keeps it off the CPU, which delayed a key press by 100 ms under load (the reader waits for that
        lock; measured with bench/estop.py, case keys). Its work is a few microseconds every ``timeout_s``."""
        if self._reader is not None:
            if self._poller is None:
                from teleop.estop import current_policy, raise_priority
                import threading
                self._poller = (threading.get_native_id(), current_policy())
                if raise_priority(self.priority) is not None:
                    self._poller = (self._poller[0], None)      # not permitted: nothing to give back
            time.sleep(timeout_s)
            return
        if self._read_one(timeout_s) is False:
            time.sleep(timeout_s)

    def close(self) -> None:
        self._closing.set()
        if self._poller is not None and self._poller[1] is not None:
            tid, (policy, prio) = self._poller
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(prio))
            except OSError:
                pass
            self._poller = None
        if self._reader is not None:
            self._reader.join(timeout=1)
        for th in self.threads:
            th.join(timeout=5)
        if self._saved is not None:
            import termios
            fd, attrs = self._saved
            try:
                termios.tcsetattr(fd, termios.TCSADRAIN, attrs)
            except Exception:
                pass
            self._saved = None
        for c in self._closers:
            try:
                c()
            except Exception:
                pass


def _describe(res: dict) -> str:
    """``applied by both sides (slave 0.4 ms, master 0.5 ms)`` or what is missing."""
    sides = res.get("sides") or {}
    got = ", ".join(f"{r} {e['ack_ms']:.1f} ms" for r, e in sorted(sides.items()) if e.get("applied"))
    if res.get("both"):
        return f"applied by both sides ({got})"
    if "both" not in res:                   # a send function of another kind (tests)
        return (f"acknowledged after {res['ack_ms']:.1f} ms" if res.get("acknowledged") and res.get("ack_ms")
                is not None else "NOT acknowledged by either side")
    missing = [r for r in ("master", "slave") if not (sides.get(r) or {}).get("applied")]
    return f"NOT applied by {' and '.join(missing)}" + (f" (applied by {got})" if got else "")
