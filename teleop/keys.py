"""The demo's emergency-stop keys (``e`` stops both sides, ``c`` clears), read from the demo's terminal.

See :class:`KeyControl`; :mod:`teleop.demo` opens it when stdin is a terminal.
"""

from __future__ import annotations

import os
import sys
import threading
import time


class KeyControl:
    """The demo's emergency-stop keys: ``e`` stops both sides, ``c`` clears. ``send(command) -> dict`` issues
    one command (:meth:`link.estop.EstopSender.send`); it runs on a background thread so the demo's wait loop
    never blocks on it. :meth:`open` returns None when stdin is not a terminal."""

    KEYS = {"e": "stop", "E": "stop", "c": "clear", "C": "clear"}

    def __init__(self, send, stdin=None, quiet: bool = False):
        self._send = send
        self._stdin = stdin
        self._saved = None
        self.quiet = quiet
        self.threads: list[threading.Thread] = []
        self.results: list[dict] = []
        self._closers: list = []

    @classmethod
    def open(cls, session: str, endpoint: str, secure: str | None = None, ready_at: float | None = None,
             stdin=None, quiet: bool = False) -> "KeyControl | None":
        stdin = sys.stdin if stdin is None else stdin
        try:
            if not stdin.isatty():
                return None
        except (AttributeError, ValueError, OSError):
            return None
        holder: dict = {}

        def opener():
            from link.estop import EstopSender
            if ready_at is not None:          # the slave listens by the shared start instant
                time.sleep(max(0.0, ready_at - time.monotonic()))
            try:
                extra, key = None, None
                if secure:
                    from link.secure import load
                    extra, key = load(secure, "operator", session, (), (endpoint,))
                holder["sender"] = EstopSender(session, (endpoint,), key=key, extra_config=extra)
            except Exception as e:            # reported on the first key press
                holder["error"] = str(e)

        t = threading.Thread(target=opener, daemon=True)
        t.start()

        def send(command_name: str) -> dict:
            from link.estop import CLEAR, STOP
            t.join()
            if "sender" not in holder:
                raise RuntimeError(f"no estop session: {holder.get('error', 'not opened')}")
            return holder["sender"].send(STOP if command_name == "stop" else CLEAR, repeat_s=1.0, wait_s=2.0)

        kc = cls(send, stdin, quiet)
        kc._closers.append(lambda: (t.join(timeout=5), holder.get("sender") and holder["sender"].close()))
        kc.single_keys()
        if not quiet:
            print("demo: press e for an emergency stop of both sides, c to clear it", flush=True)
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

    def handle(self, ch: str) -> str | None:
        """One key: start sending its command (if it has one) and return the command's name."""
        what = self.KEYS.get(ch)
        if what is None:
            return None

        def run():
            try:
                res = self._send(what)
                self.results.append(res)
                msg = (f"acknowledged after {res['ack_ms']:.1f} ms" if res.get("acknowledged")
                       else "NOT acknowledged by either side")
            except Exception as e:
                msg = f"failed: {e}"
                self.results.append({"command": what, "error": str(e)})
            if not self.quiet:
                print(f"demo: emergency {what} {msg}", flush=True)

        th = threading.Thread(target=run, daemon=True)
        th.start()
        self.threads.append(th)
        return what

    def poll(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for a key press and handle it (the demo's wait loop calls this)."""
        import select
        try:
            ready, _, _ = select.select([self._stdin], [], [], timeout_s)
        except (OSError, ValueError):
            time.sleep(timeout_s)
            return
        if ready:
            try:
                ch = os.read(self._stdin.fileno(), 1).decode(errors="replace")
            except OSError:
                return
            if ch:
                self.handle(ch)
            else:                             # end of input: stop reading keys
                time.sleep(timeout_s)

    def close(self) -> None:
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
