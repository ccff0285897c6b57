"""``lgi preview``: the interactive browser preview."""

from __future__ import annotations

import signal
import webbrowser

from lgi_gpu.cli.arguments import whole
from lgi_gpu.cli.common import DEFAULT_POSES
from lgi_gpu.datasets.ict import HELD_OUT_TAKE
from lgi_gpu.viz.preview import LOOPBACK, PreviewServer, session_from_args


def cmd_preview(args) -> int:
    session = session_from_args(args)
    server = PreviewServer(session, host=args.host, port=args.port, max_idle=args.max_idle or None)
    server.start()
    # SIGTERM (a job control `kill`, a container stop) ends the server like Ctrl-C does.
    previous = signal.signal(signal.SIGTERM, lambda *_: server._server.stop_async())
    print(f"LGI preview of {session.name} ({session.n_frames} frames) at {server.url}")
    print("  open it in a browser; stop with Ctrl-C" + (f" (or it stops after {args.max_idle:g} s idle)"
                                                        if args.max_idle else ""))
    if args.open:
        webbrowser.open(server.url)
    try:
        while not server.wait(1.0):
            pass
    except KeyboardInterrupt:
        print("stopping")
    finally:
        server.stop()
        signal.signal(signal.SIGTERM, previous)
    print("preview stopped")
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("preview", help="an interactive preview of a take in the browser (127.0.0.1)",
                              description="Serve a take on 127.0.0.1 for the browser: play and scrub, orbit, switch "
                                          "between LGI, the baselines and ground truth, markers and heatmaps, and drag "
                                          "a marker to re-solve the frame. No arguments: the embedded default.")
    p.add_argument("--index", help="an index file (default: build the default one)")
    p.add_argument("--poses", type=whole(1), default=DEFAULT_POSES,
                   help="range-of-motion poses when building (default %(default)s)")
    p.add_argument("--markers", help="a take's markers (NPZ or CSV); default: the embedded --take")
    p.add_argument("--result", help="LGI result NPZ of those markers (`lgi solve`), not solved again")
    p.add_argument("--truth", help="ground-truth NPZ with (F, V, 3) 'vertices' for --markers")
    p.add_argument("--take", default=HELD_OUT_TAKE, help="embedded take (default %(default)s), ground truth from the actor")
    p.add_argument("--frames", type=int, default=120, help="frames of the embedded take (default 120)")
    p.add_argument("--start", type=int, default=0, help="first frame of the embedded take")
    p.add_argument("--seed", type=int, default=0, help="seed of the marker noise and occlusions")
    p.add_argument("--fps", type=float, help="playback rate (default: the take's)")
    p.add_argument("--no-baselines", action="store_true", help="LGI and ground truth only")
    p.add_argument("--backend", default="auto", help="LGI backend (default auto: the best available)")
    p.add_argument("--host", default="127.0.0.1", choices=LOOPBACK)
    p.add_argument("--port", type=int, default=8765, help="port (0: any free one)")
    p.add_argument("--max-idle", type=float, default=3600.0, help="stop after this many seconds without a request "
                                                                  "(0: never; default 3600)")
    p.add_argument("--open", action="store_true", help="open the page in the default browser")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_preview)
