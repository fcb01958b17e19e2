"""A small rclpy-like logger for the DDS backend (rclpy's own logger is used on rclpy).

Lines look like rcutils' default: `[INFO] [1712345678.123456789] [node.name]: text`, on
stderr. Methods: debug/info/warn(warning)/error/fatal, each with rclpy's keyword options
`once=True`, `throttle_duration_sec=...`, `skip_first=True`.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any

LEVELS = {'debug': 10, 'info': 20, 'warn': 30, 'warning': 30, 'error': 40, 'fatal': 50, 'unset': 0}
_NAMES = {10: 'DEBUG', 20: 'INFO', 30: 'WARN', 40: 'ERROR', 50: 'FATAL'}


class Logger:
    def __init__(self, name: str, level: str | int = 'info', stream: Any = None) -> None:
        self.name = name
        self._level = LEVELS[level] if isinstance(level, str) else int(level)
        self._stream = stream
        self._lock = threading.RLock()  # reentrant: a signal handler may log mid-line
        self._once: set[tuple[str, int]] = set()
        self._last: dict[tuple[str, int], float] = {}
        self._seen: set[tuple[str, int]] = set()

    def set_level(self, level: str | int) -> None:
        self._level = LEVELS[level.lower()] if isinstance(level, str) else int(level)

    def get_effective_level(self) -> int:
        return self._level

    def is_enabled_for(self, level: str | int) -> bool:
        lv = LEVELS[level] if isinstance(level, str) else int(level)
        return lv >= self._level

    def get_child(self, name: str) -> 'Logger':
        return Logger(f'{self.name}.{name}', self._level, self._stream)

    def log(
        self,
        message: Any,
        level: int,
        *,
        once: bool = False,
        throttle_duration_sec: float | None = None,
        skip_first: bool = False,
        **_ignored: Any,
    ) -> bool:
        if level < self._level:
            return False
        caller = sys._getframe(2)
        site = (caller.f_code.co_filename, caller.f_lineno)
        with self._lock:
            if once:
                if site in self._once:
                    return False
                self._once.add(site)
            if skip_first and site not in self._seen:
                self._seen.add(site)
                return False
            self._seen.add(site)
            if throttle_duration_sec:
                now = time.monotonic()
                last = self._last.get(site)
                if last is not None and now - last < throttle_duration_sec:
                    return False
                self._last[site] = now
            t = time.time_ns()
            line = (
                f'[{_NAMES.get(level, level)}] [{t // 1_000_000_000}.{t % 1_000_000_000:09d}] '
                f'[{self.name}]: {message}\n'
            )
            stream = self._stream or sys.stderr
            try:
                stream.write(line)
                stream.flush()
            except (OSError, ValueError):
                pass
        return True

    def debug(self, message: Any, **kw: Any) -> bool:
        return self.log(message, 10, **kw)

    def info(self, message: Any, **kw: Any) -> bool:
        return self.log(message, 20, **kw)

    def warning(self, message: Any, **kw: Any) -> bool:
        return self.log(message, 30, **kw)

    warn = warning

    def error(self, message: Any, **kw: Any) -> bool:
        return self.log(message, 40, **kw)

    def fatal(self, message: Any, **kw: Any) -> bool:
        return self.log(message, 50, **kw)
