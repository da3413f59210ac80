"""Evaluation: the pairs and their network inputs (pairs), our network as a feature extractor
(extract), mutual nearest neighbours (matching), the metrics (metrics), p2net-eval
(evaluate), localisation (localize, retrieval, oracle) and the printed tables (tables)."""
