"""The driver the node and replay share.

What a message or a tick triggers, output pacing, the corrected-pose stream, run times.
"""
