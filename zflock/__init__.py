"""zflock: bounded distributed flocking of nonholonomic robots over Zenoh.

The installed layout maps the repository's top-level folders into this namespace:
``agent/`` -> ``zflock.agent``, ``world/`` -> ``zflock.world``, ``tools/`` -> ``zflock.tools``.
This package itself holds what all three share: the wire protocol, key expressions, config and
errors.
"""

__version__ = "0.1.0"
