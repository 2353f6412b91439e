"""REST API (FastAPI routers, schemas, auth)."""
