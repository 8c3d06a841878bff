"""One APIRouter per resource, mounted under /v1 by service.main."""
