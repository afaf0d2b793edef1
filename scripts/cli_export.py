"""``reliefscan render`` and ``export``: relit renderings and meshes of a reconstruction."""

from __future__ import annotations

from pathlib import Path

from scripts import cli_common


def register(sub, common) -> None:
    """Add ``render`` and ``export`` to ``sub``."""
    rd = cli_common.add_command(
        sub,
        "render",
        common,
        cmd_render,
        help="relit rendering of a reconstructed surface",
        description="Render OUT/height.tif with its colour (or albedo) under a "
        "directional light with cast shadows: the view the paper compares "
        "with a photograph (Fig. 11).",
    )
    rd.add_argument("out", type=Path, help="reconstruction output folder (with height.tif)")
    rd.add_argument(
        "--azimuth",
        type=cli_common.FINITE,
        default=0.0,
        help="light azimuth in degrees from image right toward image up (default 0)",
    )
    rd.add_argument(
        "--elevation",
        type=cli_common.FINITE,
        default=45.0,
        help="light elevation above the horizontal in degrees (default 45)",
    )
    rd.add_argument(
        "--raking",
        action="store_true",
        help="raking-light preset: elevation 12° (wedges throw long shadows)",
    )
    rd.add_argument(
        "--ambient", type=cli_common.FRACTION, default=0.1, help="ambient fraction (default 0.1)"
    )
    rd.add_argument("--no-shadows", action="store_true", help="no cast shadows")
    rd.add_argument("--png16", action="store_true", help="16-bit linear PNG instead of 8-bit sRGB")
    rd.add_argument(
        "-o",
        "--output",
        type=Path,
        default=None,
        help="output file (default OUT/render_az{A}_el{E}.png)",
    )

    ex = cli_common.add_command(
        sub,
        "export",
        common,
        cmd_export,
        help="write the surface as PLY, OBJ, GLB or STL, or a PTM for RTIViewer",
        description="Mesh OUT/height.tif (mm, with colours and normals) into the "
        "format given by the file suffix: .ply (binary, GigaMesh/MeshLab "
        "header comments), .obj, .glb or .stl.  FILE.ptm: a "
        "Polynomial Texture Map (PTM 1.2, LRGB) fitted to renderings "
        "of OUT (the model of reliefscan render, no cast shadows) at "
        "75 lights over the hemisphere, for RTIViewer and other RTI "
        "readers.",
    )
    ex.add_argument("out", type=Path, help="reconstruction output folder (with height.tif)")
    ex.add_argument(
        "mesh", type=Path, metavar="FILE", help="file to write (.ply, .obj, .glb, .stl; .ptm)"
    )
    ex.add_argument(
        "--step",
        type=cli_common.POSITIVE_INT,
        default=1,
        help="decimation: every k-th row/column (default 1)",
    )
    ex.add_argument(
        "--ambient",
        type=cli_common.FRACTION,
        default=None,
        help=".ptm: ambient fraction of the renderings (default 0.1, as render)",
    )
    ex.add_argument(
        "--ward",
        action="store_true",
        help=".ptm: add the fitted Ward specular lobe (the viewer's Ward mode)",
    )


def cmd_render(args) -> int:
    from acquisition.export.render import render_output

    path = render_output(
        args.out,
        azimuth_deg=args.azimuth,
        elevation_deg=args.elevation,
        raking=args.raking,
        ambient=args.ambient,
        shadows=not args.no_shadows,
        png16=args.png16,
        output=args.output,
    )
    if not args.quiet:
        print(f"wrote {path}")
    return cli_common.EXIT_OK


def cmd_export(args) -> int:
    from acquisition.errors import ReliefscanError

    if Path(args.mesh).suffix.lower() == ".ptm":  # an RTI file, for RTIViewer
        from acquisition.export.viewer.ptm import export_ptm

        if args.step != 1:
            raise ReliefscanError("--step: meshes only (a PTM keeps every pixel)")
        path, fit = export_ptm(args.out, args.mesh, ambient=args.ambient, ward=args.ward)
        if not args.quiet:
            print(
                f"wrote {path} (PTM 1.2 LRGB, {fit.rgb.shape[1]} x {fit.rgb.shape[0]} px, "
                f"fitted to {len(fit.lights)} renderings: RMS {100 * fit.rms:.2g} %, max "
                f"{100 * fit.max_abs:.2g} % of full scale)"
            )
        return cli_common.EXIT_OK
    if args.ward or args.ambient is not None:
        raise ReliefscanError("--ward and --ambient: PTM files only (FILE.ptm)")
    from acquisition.export.render import export_mesh

    path = export_mesh(args.out, args.mesh, step=args.step)
    if not args.quiet:
        print(f"wrote {path}")
    return cli_common.EXIT_OK
