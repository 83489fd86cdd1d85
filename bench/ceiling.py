"""The ceiling: the most trivial FastAPI endpoint, served by the same uvicorn on the same machine."""

from fastapi import FastAPI

app = FastAPI()


@app.get("/ping")
def ping() -> dict[str, bool]:
    return {"ok": True}
