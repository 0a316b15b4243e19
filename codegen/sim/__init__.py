"""Closed-loop use of a built solver: the log, the loop, summaries, figures, the benchmark."""
