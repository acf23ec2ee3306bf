"""``lsw view RUN_DIR [--port P] [--host H]``: the run's Gaussian map, trajectory and keyframes in a browser
(viser; the optional viz extra). Serves until Ctrl-C / SIGTERM; on a remote machine forward the port."""
from __future__ import annotations

import signal
import socket
import sys
import threading


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("view", help="serve a run's Gaussian map and trajectory in the browser (lsw[viz])",
                              description="Serve the merged (or refined) Gaussian map, the trajectory and the "
                                          "keyframe cameras of RUN_DIR with viser; click a camera to view from it.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="folder written by lsw run (and lsw eval)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if busy; 0: any)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1, this machine only; 0.0.0.0: every interface)")
    p.add_argument("--max-gaussians", type=int, default=0, metavar="N",
                   help="show at most N Gaussians, uniformly subsampled (default 0: all)")
    p.set_defaults(func=run, uses_warp=False)


def run(args) -> int:
    from lsw.viz import require
    require("viser", "lsw view")
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be in 0..65535, got {args.port}")
    import logging
    logging.getLogger("websockets").setLevel(logging.WARNING)     # no line per browser connection
    from lsw.viz.map_view import load_run_scene, serve_scene
    scene = load_run_scene(args.run_dir, max_gaussians=args.max_gaussians)
    server = serve_scene(scene, host=args.host, port=args.port)
    port = server.get_port()
    local = "localhost" if args.host in ("127.0.0.1", "localhost", "0.0.0.0", "::") else args.host
    print(f"lsw view: {scene.run_dir} ({len(scene.gaussians['means']):,} Gaussians from {scene.source}, "
          f"{len(scene.keyframes)} keyframes)")
    print(f"lsw view: open http://{local}:{port}/  (Ctrl-C stops)")
    print(f"lsw view: on a remote machine, forward the port first: ssh -N -L {port}:localhost:{port} "
          f"{_user()}@{socket.gethostname()}", flush=True)
    stop = threading.Event()
    main_thread = threading.current_thread() is threading.main_thread()
    # SIGINT and SIGTERM stop the server, also where SIGINT came ignored (a background job of a script)
    stoppers = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in stoppers} if main_thread else {}
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        server.stop()
    print("lsw view: stopped", file=sys.stderr)
    return 0


def _user() -> str:
    import getpass
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "USER"
