"""``reliefscan view``: write the offline relighting viewer of a reconstruction.

Wired into the ``reliefscan`` command line by ``scripts/cli.py`` calling :func:`register`;
also runs alone as ``python -m scripts.cli_view``.

    reliefscan view OUT [--open] [--serve [--port N]] [--overwrite] [--tile PX]
                        [--mesh-vertices N]

Writes ``OUT/viewer/index.html`` and its data (see :mod:`acquisition.export.viewer.build`).  The page
works from the disk with no network; ``--serve`` serves it on 127.0.0.1 for browsers that
refuse local pages.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from scripts import cli_common
from scripts.cli_common import EXIT_OK

DESCRIPTION = (
    "Write OUT/viewer/: an offline web page (WebGL2) that relights the surface under "
    "any light (the model of reliefscan render), in colour, shading, specular "
    "enhancement, normal map, height colour map and an all-sides composite; measures "
    "distances and height profiles (CSV); and shows the mesh in 3D.  Open "
    "OUT/viewer/index.html from the disk; no server or network needed."
)


def register(subparsers, common_parent: argparse.ArgumentParser | None = None):
    """Add the ``view`` subcommand to ``subparsers`` (``common_parent``: shared options)."""
    v = cli_common.add_command(
        subparsers,
        "view",
        common_parent,
        cmd_view,
        help="write an offline relighting viewer (OUT/viewer/index.html)",
        description=DESCRIPTION,
    )
    v.add_argument("out", type=Path, help="reconstruction output folder")
    v.add_argument("--open", action="store_true", help="open the page in the default browser")
    v.add_argument(
        "--serve",
        action="store_true",
        help="serve the viewer on http://127.0.0.1 (until Ctrl-C) for browsers that "
        "refuse pages from local files",
    )
    v.add_argument("--port", type=int, default=0, help="port for --serve (default: a free one)")
    v.add_argument(
        "--no-build",
        action="store_true",
        help="with --serve or --open: use the existing OUT/viewer as it is",
    )
    v.add_argument("--overwrite", action="store_true", help="replace an existing OUT/viewer")
    v.add_argument(
        "--tile",
        type=int,
        default=512,
        help="tile side of the image pyramid in pixels (power of two; default 512)",
    )
    v.add_argument(
        "--mesh-vertices",
        type=int,
        default=250_000,
        help="most vertices of the 3D tab's mesh (default 250000)",
    )
    return v


def cmd_view(args) -> int:
    from acquisition.errors import ReliefscanError
    from acquisition.export.viewer import VIEWER_DIR, ViewerConfig, serve_viewer, write_viewer

    folder = Path(args.out) / VIEWER_DIR
    if args.no_build:
        if not (args.serve or args.open):
            raise ReliefscanError("--no-build: only with --serve or --open")
        if not (folder / "index.html").is_file():
            raise ReliefscanError(f"{folder}: no index.html (run reliefscan view OUT first)")
        index = folder / "index.html"
    else:
        index = write_viewer(
            args.out,
            overwrite=args.overwrite,
            config=ViewerConfig(tile=args.tile, mesh_vertices=args.mesh_vertices),
        )
        if not args.quiet:
            print(f"wrote {index}")
    if args.serve:
        server = serve_viewer(folder, args.port)
        print(f"serving {folder} at {server.url} (Ctrl-C to stop)", flush=True)
        if args.open:
            import webbrowser

            webbrowser.open(server.url)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            server.close()
        return EXIT_OK
    if args.open:
        import webbrowser

        if not webbrowser.open(index.resolve().as_uri()):
            print(f"reliefscan: could not start a browser; open {index}", file=sys.stderr)
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    from scripts.cli import main

    sys.exit(main(["view", *sys.argv[1:]]))
