"""iIL Studio: interpretable imitation learning with symbolic rewards, with people in the loop.

The package follows the method's loop: demonstrations → expert cost → reward tree
(:mod:`iil_studio.symbolic`, found by :mod:`iil_studio.discovery`) → policy → rollouts →
people → reward tree.
"""

__version__ = "0.1.0"
