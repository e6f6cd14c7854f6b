"""Device layer: the register map and the rig interface.

The register map, bottom up (each module imports only those before it): ``signals`` (types,
bits, value objects), ``codec`` (per-signal encode/decode), ``spancodec`` (compiled whole-span
codec), ``regmap`` (``RegisterMap``), ``registers`` (the signal table, ``DEFAULT_MAP`` /
``SPLIT_MAP`` and the public API). The rig: ``protocol`` (the interface), ``modbus``, ``fake``
and ``profile``.
"""
