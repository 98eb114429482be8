"""The upload service: phones send drives over HTTP (app.py), the service keeps its
devices and uploads in its own database (registry.py), the bytes land in ``incoming/``
on the object store or a folder (incoming.py), and each completed upload is ingested
by id (ingestion.py) inline, by a Prefect deployment run, or by the scheduled ingest.

A package of flows/ because it is a composition root like the CLI and the flows: it
wires settings, the lake and Prefect together and owns no data format of its own.
"""
