"""One router per resource (the "bigger applications" layout of FastAPI)."""
