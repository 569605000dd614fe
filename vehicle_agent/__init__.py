"""The vehicle daemon (``livemap-vehicle``): frame source -> stages up to y -> ship -> local map replica.

Not built yet: it lands with the runtime issue. Frame sources it will read are in ``livemap.sources``.
"""
