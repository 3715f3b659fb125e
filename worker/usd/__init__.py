"""The USD edge: the only package (with the USD importer) that imports pxr."""
