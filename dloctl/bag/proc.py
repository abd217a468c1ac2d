"""The bag writer process: ``python -m dloctl.bag.proc`` (started by :class:`dloctl.bag.sink.BagSink`).

Reads batches from stdin (8-byte little-endian length + a pickled list): first
``("open", path, storage, config_yaml, epoch_ns, shapes_period_s, flush_period_s)``, then the sink's items
(``("start", setup)``, records, ``("end", summary, dropped)``). At the end of stdin — the sink closed it,
or the loop's process died, even by SIGKILL — it closes the bag, so everything that reached it is kept in
a complete bag. It runs in its own session and ignores SIGINT: Ctrl-C in the terminal stops the loop,
which then ends the recording. Exit 0, or 1 with one line on stderr.
"""

from __future__ import annotations

import pickle
import signal
import sys
from pathlib import Path
from typing import Any

from dloctl.signals import ignore

__all__ = ["main"]


def main() -> int:
    ignore(signal.SIGINT)
    from dloctl.bag.sink import Recorder

    stream = sys.stdin.buffer
    recorder: Recorder | None = None
    dropped = 0
    failed = ""
    try:
        while True:
            head = stream.read(8)
            if len(head) < 8:
                break
            data = stream.read(int.from_bytes(head, "little"))
            batch: list[Any] = pickle.loads(data)  # noqa: S301  # from our own parent process, over a private pipe
            for item in batch:
                if isinstance(item, tuple) and item[0] == "open":
                    _, path, storage, config, epoch_ns, shapes_s, flush_s = item
                    recorder = Recorder(Path(path), storage, config, epoch_ns, shapes_s, flush_s).open()
                elif recorder is None or failed:
                    continue
                elif isinstance(item, tuple) and item[0] == "end":
                    dropped = int(item[2])
                    recorder.handle(("end", item[1]))
                else:
                    recorder.handle(item)
    except Exception as err:  # noqa: BLE001  # one line for the parent; the bag is still closed below
        failed = f"{type(err).__name__}: {err}".splitlines()[0]
    finally:
        if recorder is not None:
            try:
                recorder.close(dropped)
            except Exception as err:  # noqa: BLE001
                failed = failed or f"{type(err).__name__}: {err}".splitlines()[0]
    if failed:
        print(f"bag writer: {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
