"""Domain services: plain functions over a database session, the index and the pipeline.

Nothing here imports fastapi; errors are the ``app.core.errors`` tree.
"""
