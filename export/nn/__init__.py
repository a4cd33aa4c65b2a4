"""The torch networks: KPConv-FPN backbone, geometric transformer, matching heads, losses."""
