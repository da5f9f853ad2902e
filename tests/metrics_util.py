"""metrics.json without its wall times: what two runs of a deterministic study must share exactly."""


def strip_times(doc):
    if isinstance(doc, dict):
        return {k: strip_times(v) for k, v in doc.items()
                if not (k.endswith("time_s") or k.endswith("_per_s") or k in ("timings_s", "elapsed_s"))}
    if isinstance(doc, list):
        return [strip_times(v) for v in doc]
    return doc
