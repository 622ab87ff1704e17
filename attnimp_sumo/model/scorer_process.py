"""The model side of the co-simulation: a process that scores batches of scenes (torch, no libsumo).

Started by :class:`attnimp_sumo.sim.cosim.client.ScorerClient` as ``python -m attnimp_sumo.model.scorer_process``
(a subprocess, so it also runs under a pebble or Ray worker, whose processes may not start
``multiprocessing`` children). Messages are :mod:`attnimp_sumo.common.pipe` frames (length-prefixed
pickles): requests on stdin, replies on the process's original stdout (fd 1 is pointed at stderr at
start, so a stray print cannot corrupt the stream). ``--importance`` is the ``[importance]`` section as
JSON (``config.to_dict`` of an ``ImportanceConfig``), rebuilt here with ``config.from_dict``; one that is
not valid is answered ``("fatal", 0, text)``, as an unreadable checkpoint is.

Requests: ``("score", request_id, [Scene, ...])``; ``None`` = finish. Replies:
``("ready", {"a2a_kind", "names", "layers", "load_seconds"})`` once, then per request
``("scores", request_id, arrow_ipc_bytes, busy_seconds)`` where the Arrow table is exactly what
``attnimp score`` writes for those scenes (``scoring.table.scores_table``), or ``("error", request_id, text)``.

A reader thread drains stdin while the model computes, so the simulation process never blocks on a full
pipe while the scorer is busy.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import sys
import threading
import time
import traceback
from typing import BinaryIO

from attnimp_sumo.common.config import ImportanceConfig, from_dict
from attnimp_sumo.common.pipe import read_message, write_message


def _reader(stream: BinaryIO, inbox: queue.Queue) -> None:
    while True:
        try:
            msg = read_message(stream)
        except (EOFError, OSError):
            inbox.put(None)
            return
        inbox.put(msg)
        if msg is None:
            return


def serve(checkpoint: str, cfg: ImportanceConfig, threads: int, die_after: int, out: BinaryIO,
          stream_in: BinaryIO) -> int:
    """Load the checkpoint, then answer requests until ``None`` or the end of the input."""
    t_load = time.perf_counter()
    inbox: queue.Queue = queue.Queue()  # drained from the start: the simulation never blocks on a full pipe
    threading.Thread(target=_reader, args=(stream_in, inbox), daemon=True).start()
    import pyarrow as pa
    import torch

    from attnimp_sumo.model.checkpoints import load_checkpoint
    from attnimp_sumo.model.importance import score_scenes, scorers
    from attnimp_sumo.scoring.table import scores_table

    if threads > 0:
        torch.set_num_threads(threads)
    try:
        model = load_checkpoint(checkpoint)
    except ValueError as e:
        write_message(out, ("fatal", 0, str(e).splitlines()[0]))
        return 2
    kind = model.cfg.a2a_kind
    names = list(scorers(kind, cfg))
    layers = model.cfg.a2a_layers
    write_message(out, ("ready", {"a2a_kind": kind, "names": names, "layers": layers,
                                  "load_seconds": time.perf_counter() - t_load}))
    served = 0
    while True:
        msg = inbox.get()
        if msg is None:
            return 0
        _, rid, scenes = msg
        if die_after and served >= die_after:  # test hook: the scorer dies mid-run
            os._exit(9)
        t = time.perf_counter()
        try:
            results = score_scenes(model, scenes, cfg)
            table = scores_table(scenes, results, kind, names, layers)
            sink = pa.BufferOutputStream()
            with pa.ipc.new_stream(sink, table.schema) as w:
                w.write_table(table)
            write_message(out, ("scores", rid, sink.getvalue().to_pybytes(), time.perf_counter() - t))
        except Exception:  # noqa: BLE001 - a failed batch is a reply, not a dead scorer
            write_message(out, ("error", rid, traceback.format_exc(limit=3).strip().splitlines()[-1]))
        served += 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m attnimp_sumo.model.scorer_process", description=__doc__)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--importance", default="{}", help="the [importance] section as JSON")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--die-after", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # anything printed from here on goes to stderr, never into the reply stream
    sys.stdout = sys.stderr
    try:
        cfg = from_dict(ImportanceConfig, json.loads(args.importance), "importance")
    except ValueError as e:  # JSONDecodeError included
        write_message(out, ("fatal", 0, f"--importance: {str(e).splitlines()[0]}"))
        return 2
    try:
        return serve(args.checkpoint, cfg, args.threads, args.die_after, out, sys.stdin.buffer)
    except (BrokenPipeError, KeyboardInterrupt):
        return 1


if __name__ == "__main__":
    sys.exit(main())
