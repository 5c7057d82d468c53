"""``python -m abot_edge.loop --graph-worker``: the pose-graph child process
(``graph._GraphProcess`` starts it; run from here rather than as
``abot_edge.loop.graph`` so the module is not imported twice)."""

import sys

from .graph import _graph_worker_main

if "--graph-worker" in sys.argv:
    _graph_worker_main()
