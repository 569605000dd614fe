"""The vehicle daemon (``livemap-vehicle``): frame source -> stages up to y -> ship -> local map replica."""
