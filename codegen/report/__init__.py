"""Reports on one closed-loop run, from its log alone: the summary, the side-by-side
comparison of two runs, the figures and the interactive replay."""
