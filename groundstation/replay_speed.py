"""The replay's speed factors (x real time): what ``groundstation replay --speed`` accepts
(groundstation/cli.py) and what the + / - keys stay within (``ReplaySource.set_speed``,
groundstation/source.py).

It imports nothing: the command line reads it to check ``--speed`` before the heavy modules
(pymavlink, textual) are imported.
"""

MIN_SPEED, MAX_SPEED = 1 / 64, 1024.0
