"""Device layer: the register map and the rig interface.

The register map, bottom up (each module imports only those before it): ``signals`` (types,
bits, value objects), ``codec`` (per-signal encode/decode; every formula is
``kernels/codec.py``'s), ``spancodec`` (whole-span codec), ``regmap`` (``RegisterMap``),
``registers`` (the signal table, ``DEFAULT_MAP`` / ``SPLIT_MAP`` and the public API). The rig:
``protocol`` (the interface); ``modbus`` (one Modbus device: ``fc23`` its cycle link,
``framecodec`` its compiled FC23 codec, ``pollclient`` its pymodbus clients); ``multidevice``
(a rig of several: ``transport`` the connections, ``rigframe`` the frame and its
substitutes); ``profile`` (``profiledoc`` the JSON forms, ``layout`` the devices and their
plans, ``roles`` the signal names); ``fake``.
"""
