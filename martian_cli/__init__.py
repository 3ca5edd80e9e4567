"""MARTIAN: the data side of mars-mbl (sites, products, sun, cameras, rendering)."""
