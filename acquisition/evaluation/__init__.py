"""Evaluation: accuracy against a truth (:mod:`.metrics`, with its statistics and per-shape
figures in :mod:`.figures`), the paper's Section 4 table (:mod:`.paper`), its plots
(:mod:`.plots`) and the real fringe boards (:mod:`.phase_real`)."""
