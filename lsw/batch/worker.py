"""Worker process of the local executor: ``python -m lsw.batch.worker JOB_DIR DEVICE CHECKPOINT_EVERY``
reads one job (``Job.to_dict()`` as JSON) from stdin and runs it (lsw.batch.job.run_job) into JOB_DIR.

Its stdout / stderr go to JOB_DIR/log.txt (the pool opens it). Exit code: 0 ok, 1 failed, 130
interrupted (the record in JOB_DIR/job.json says which, with the error). The process holds one job
only, so a crash, a kill or an out-of-memory death takes nothing else down and leaves no state behind.
"""
from __future__ import annotations

import json
import logging
import sys


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 3:
        print("usage: python -m lsw.batch.worker JOB_DIR DEVICE CHECKPOINT_EVERY < job.json", file=sys.stderr)
        return 2
    job_dir, device, every = argv[0], argv[1], int(argv[2])
    job = json.loads(sys.stdin.read())
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    import warp as wp
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    from lsw.batch.job import run_job
    rec = run_job(job, job_dir, device=device, checkpoint_every=every, capture=False)
    return {"ok": 0, "failed": 1}.get(rec["status"], 130)


if __name__ == "__main__":
    sys.exit(main())
