"""The only code that writes the output store (Zarr arrays, Delta Lake manifest tables), behind one session."""
