"""``synxray serve``: the live C-arm simulator in the browser (one CT, one page, a WebSocket)."""

from __future__ import annotations

import signal
import sys

from synxray.commands import UsageError
from synxray.commands._ct import add_input_args, load_input

_LOOPBACK = ("127.0.0.1", "localhost", "::1")


def add_parser(sub) -> None:
    c = sub.add_parser("serve", help="live C-arm simulator in the browser (needs the 'serve' extra)")
    add_input_args(c)
    c.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    c.add_argument(
        "--allow-host",
        action="append",
        default=[],
        metavar="NAME",
        help="also answer to this Host name (repeatable; e.g. a DNS name of this machine); every other "
        "name is refused, whatever --host, against DNS rebinding",
    )
    c.add_argument("--port", type=int, default=8000, help="TCP port (default 8000; 0 picks a free one)")
    c.add_argument("--size", type=int, default=256, help="initial detector pixels per side (default 256)")
    c.add_argument(
        "--max-size", type=int, default=1024, help="largest detector size the page may ask for (default 1024)"
    )
    c.add_argument(
        "--model",
        default="lut",
        choices=("lut", "attenuation", "physics"),
        help="initial model (default lut; physics: 120 kVp, 1 mAs, no noise until the page asks)",
    )
    c.add_argument(
        "--splat",
        default="auto",
        choices=("auto", "nearest", "area", "bilinear"),
        help="initial voxel splat (default auto: rays for attenuation, the area splat for lut, free of grid "
        "artefacts; nearest is the thesis, with a cross through the principal point where a voxel is not one pixel)",
    )
    c.add_argument(
        "--budget-ms",
        type=float,
        default=35.0,
        help="frame budget of the preview frames sent while the pose moves, ms (default 35); the "
        "full-quality frame follows when the pose stops",
    )
    c.add_argument(
        "--backend",
        default="auto",
        help="auto (default: warp on a CUDA device, else numba, the faster CPU path), warp or numba",
    )
    c.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: best present)")
    c.add_argument(
        "--idle-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="close a connection that sends nothing for S seconds, or takes that long for one request "
        "(default 30; an open page is pinged, so it stays)",
    )
    c.add_argument(
        "--max-connections",
        type=int,
        default=256,
        metavar="N",
        help="most connections open at once; more are answered 503 (default 256)",
    )
    c.set_defaults(func=run)


def _input_args(args) -> list[str]:
    """``synxray carm`` arguments that load the same volume as ``args``."""
    out = [args.input]
    if args.view != "slice":
        out += ["--view", args.view]
    if tuple(args.window) != (-1000.0, 1000.0):
        out += ["--window", *(repr(float(v)) for v in args.window)]
    if args.series:
        out += ["--series", args.series]
    if args.resample != "isotropic":
        out += ["--resample", args.resample]
    if args.insert is not None:
        out += ["--insert", str(args.insert)]
    if args.spacing is not None:
        out += ["--spacing", *(repr(float(v)) for v in args.spacing)]
    return out


def run(args) -> int:
    _check_options(args)
    from synxray.serve.app import (
        allowed_hosts_for,
        bind_socket,
        create_app,
        make_server,
        new_token,
        reachable_address,
    )
    from synxray.serve.simulator import Simulator

    remote = args.host not in _LOOPBACK
    shown_host = reachable_address(args.host) if remote else args.host
    # an allow-list whatever the bind address; the printed address is one of its names
    hosts = allowed_hosts_for(args.host, [*args.allow_host, *([shown_host] if remote else [])])
    token = new_token() if remote else None  # reachable from other machines: the URL carries a secret
    from synxray._shared.progress import quiet, stage

    sock = bind_socket(args.host, args.port)  # a busy port fails before the CT loads
    try:
        stage("loading the CT and compiling the first frame")
        vol = load_input(args)
        sim = Simulator(
            vol,
            model=args.model,
            splat=args.splat,
            size=args.size,
            max_size=args.max_size,
            backend=args.backend,
            device=args.device,
            input_args=_input_args(args),
            budget_s=args.budget_ms / 1000.0,
        )
        sim.render(sim.defaults)  # compile the kernels before the first page asks
        sim.warm_levels()  # build the preview levels and compile their kernels too
        server = make_server(
            create_app(sim, allowed_hosts=hosts, token=token),
            idle_s=args.idle_timeout,
            max_connections=args.max_connections,
        )
        port = sock.getsockname()[1]
        shown = f"[{shown_host}]" if ":" in shown_host else shown_host
        quiet()  # ready: no more status lines while it serves
        _announce(args, vol, sim, hosts, shown, port, token, remote)
        # uvicorn re-raises the signal that stopped it once it has shut down; turn SIGTERM into the
        # same clean exit as Ctrl-C
        previous = signal.signal(signal.SIGTERM, _raise_interrupt)
        try:
            server.run(sockets=[sock])
        except KeyboardInterrupt:
            pass
        finally:
            signal.signal(signal.SIGTERM, previous)
    finally:
        sock.close()
    print("synxray serve: stopped", flush=True)
    return 0


def _check_options(args) -> None:
    """Refuse an option out of range, or a missing serve extra, before anything is loaded."""
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port {args.port} is out of range; use 0..65535")
    if not 16 <= args.max_size <= 4096:
        raise UsageError(f"--max-size {args.max_size} is out of range; use 16..4096")
    if not 1 <= args.budget_ms <= 10000:
        raise UsageError(f"--budget-ms {args.budget_ms:g} is out of range; use 1..10000")
    if not 16 <= args.size <= args.max_size:
        raise UsageError(f"--size {args.size} is out of range; use 16..{args.max_size} (--max-size)")
    if not 1 <= args.idle_timeout <= 3600:  # NaN fails too
        raise UsageError(f"--idle-timeout {args.idle_timeout:.6g} is out of range; use 1..3600 seconds")
    if not 1 <= args.max_connections <= 65536:
        raise UsageError(f"--max-connections {args.max_connections} is out of range; use 1..65536")
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
        import websockets  # noqa: F401
    except ImportError as exc:
        raise UsageError(
            f"synxray serve needs the serve extra ({exc.name} is missing): pip install torch==2.13.0 -e '.[serve]'"
        ) from None


def _announce(args, vol, sim, hosts, shown, port, token, remote) -> None:
    """Print the address to open (with its token when reachable from other machines)."""
    if remote:
        print(
            f"synxray serve: listening on {args.host}: the address below carries an access token; "
            "requests without it are refused (share it only with those who may use the simulator)",
            file=sys.stderr,
        )
        print(
            f"synxray serve: answering to Host {', '.join(hosts)} only (add names with --allow-host)",
            file=sys.stderr,
        )
    url = f"http://{shown}:{port}/" + (f"?token={token}" if token else "")
    print(
        f"synxray serve: {vol.shape[0]}x{vol.shape[1]}x{vol.shape[2]} voxels, backend {sim.backend}; "
        f"open {url} (Ctrl-C stops)",
        flush=True,
    )


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt
