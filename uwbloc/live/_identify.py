"""``python -m uwbloc.live._identify``: the noise identification of :func:`uwbloc.live.online.identify`
in a child process (pickled arguments on stdin, pickled result on stdout).

A plain child process rather than multiprocessing: its "spawn" start re-imports the
parent's main module, which re-runs any script that calls the live runner without an
``if __name__ == "__main__"`` guard. The pickles only ever travel between this package's
parent and child over a pipe.
"""

from __future__ import annotations

import pickle
import subprocess
import sys

from uwbloc.live.online import identify


def run_in_child(*args):
    p = subprocess.run([sys.executable, "-m", "uwbloc.live._identify"], input=pickle.dumps(args),
                       capture_output=True, check=False)
    if p.returncode != 0:
        raise RuntimeError(f"noise identification process exited {p.returncode}: "
                           f"{p.stderr.decode('utf-8', 'replace')[-500:]}")
    return pickle.loads(p.stdout)


def main() -> None:
    args = pickle.loads(sys.stdin.buffer.read())
    res = identify(*args)
    sys.stdout.buffer.write(pickle.dumps(res))


if __name__ == "__main__":
    main()
