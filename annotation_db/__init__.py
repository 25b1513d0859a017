"""Annotation database: SQLAlchemy models, migrations, queries and training-set exporters (no MuJoCo/FastAPI)."""
