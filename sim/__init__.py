"""Procedural drone world: terrain, a CPU ray-cast renderer, camera paths with ground truth.

It makes the built-in demo (synthetic drone videos served on 127.0.0.1) and, later, the
closed-loop evaluation simulator.
"""
