"""Phase error of every estimator on the real board (issue 13), the README's table (not a test).

    reliefscan bench --phase-real [DIR] [--json FILE]
    python -m scripts.bench.phase_real [DIR] [--json FILE]

DIR: the ``fringes-real`` folder (default ``$RELIEFSCAN_DATA/fringes-real`` or
``../shared/data/fringes-real``).  For the two finest frequencies (F = 4, period ~22 px; F = 3,
~90 px), every disjoint N-step set of the 12 frames (N = 12, 6, 4, 3) and every estimator:
the RMS phase error against the 12-step least-squares phase after a degree-2 surface over the
mask (acquisition/phase_real.py), worst and mean over the sets.
"""

import sys

ESTIMATOR_NOTES = {
    "lsq": "N-step least squares, nominal steps (the pipeline's default)",
    "four_step": "atan2(I3 - I1, I0 - I2)",
    "carre": "Carré, step estimated (as the pipeline ran it before)",
    "lsq + compensation": "phase-error curve (orders N, 2N, ...) estimated on the board itself",
    "carre + compensation": "phase-error curve (orders 1..8) estimated on the board itself; "
    "refused where it folds the phase over (not invertible)",
    "lsq, measured steps": "least squares with the per-frame steps measured on the frames",
}


def format_table(result: dict) -> str:
    from acquisition.evaluation.phase_real import summary_table

    rows = summary_table(result)
    refused = {
        (r["estimator"], r["n_steps"]) for r in result["rows"] if r.get("compensated") is False
    }
    freqs = sorted({f for r in rows for f in r if isinstance(f, int)}, reverse=True)
    head = "| estimator | N | " + " | ".join(f"F={f} worst / mean (rad RMS)" for f in freqs)
    lines = [head + " |", "|---|---|" + "---|" * len(freqs)]
    for r in rows:
        cells = []
        for f in freqs:
            v = r.get(f)
            cells.append("-" if v is None else f"{v['max']:.4f} / {v['mean']:.4f} ({v['sets']})")
        name = r["estimator"] + (" (split halves)" if r["n_steps"] == 12 else "")
        if (r["estimator"], r["n_steps"]) in refused:
            name += (
                " (refused on some or all sets: the curve is not invertible or not "
                "reproducible; those sets stay uncompensated)"
            )
        lines.append(f"| {name} | {r['n_steps']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run(folder=None, json_path=None, quiet=False) -> dict:
    from acquisition.evaluation.phase_real import evaluate_board, load_board
    from kernels import runtime
    from scripts.bench.benchmarking import machine_info, write_json

    info = runtime.ensure_initialized()
    board = load_board(folder)
    result = evaluate_board(board)
    result["machine"] = machine_info(info)
    result["estimators"] = ESTIMATOR_NOTES
    if not quiet:
        print(
            f"real board {board.folder}: phase error against the 12-step least-squares phase, "
            f"degree-{result['surface_degree']} surface removed over the mask; worst / mean "
            f"over the disjoint sets (their number)"
        )
        print(format_table(result))
    if json_path:
        write_json(json_path, result, default=float, announce=not quiet)
    return result


def main(argv=None) -> int:
    from scripts.bench.benchmarking import folder_bench_parser

    args = folder_bench_parser(__doc__).parse_args(argv)
    run(args.folder, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
