"""The service's storage: SQLAlchemy models, engine set-up, Alembic migrations and the queries.

The database is the source of truth: everything else (the FAISS indexes) is rebuilt from it.
"""
