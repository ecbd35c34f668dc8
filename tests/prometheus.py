"""Reading the service's /metrics text in tests: a sample's value by name and the labels that matter to the test
(the others, such as the model and version every sampler metric carries, are summed over)."""

from __future__ import annotations

from prometheus_client.parser import text_string_to_metric_families


def metric(text: str, name: str, **labels: str) -> float:
    """The sum of samples called `name` (e.g. irvs_rejected_total) whose labels include `labels`; 0 if none."""
    total = 0.0
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == name and all(sample.labels.get(k) == v for k, v in labels.items()):
                total += sample.value
    return total


def has_metric(text: str, name: str, **labels: str) -> bool:
    """Whether any sample called `name` has labels including `labels`."""
    return any(
        sample.name == name and all(sample.labels.get(k) == v for k, v in labels.items())
        for family in text_string_to_metric_families(text)
        for sample in family.samples
    )
