"""Thin click wrappers: parse flags -> build a config -> call a library step."""
