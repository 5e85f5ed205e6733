"""Sharing scorers on the Hugging Face Hub (placeholder: filled in by the Hub issue)."""


class PrefflowHubMixin:
    """Hub behaviour of `PrefflowPolicy` (model card, scorer-only uploads). Mixed in before PreTrainedPolicy."""


def main() -> None:
    raise SystemExit("prefflow-push is not implemented yet.")
