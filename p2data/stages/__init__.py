"""Build steps: each composes readers, geometry and writers and returns what it wrote."""
