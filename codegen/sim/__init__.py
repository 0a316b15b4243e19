"""The closed loop: the log (SimLog, log.json), the loop over a built solver, the plants."""
