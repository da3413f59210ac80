"""Readers of raw RGB-D sources, one module per source (7-Scenes first)."""
