"""Sharing `prefflow` scorers on the Hugging Face Hub: model cards, scorer-only uploads, safe downloads.

A scorer repo holds the scorer only: `model.safetensors` (the scorer's tensors, a few MB), `config.json` (with the
base reference and the base weights' fingerprint), the processors (`policy_*processor*.json` + their step
safetensors), `train_config.json` and our model card `README.md`. The base policy is never uploaded; loading
resolves it from the recorded reference (`base_path` + `base_revision`, overridable at load time) and checks it
against `base_fingerprint`.

LeRobot 0.7's end of training (`lerobot.common.train_utils.publish_trained_model`) makes four commits:
`policy.push_to_hub(repo_id)` (ours, `PrefflowHubMixin`: the upload checked to be scorer-only, with our card), the
preprocessor, the postprocessor, then LeRobot's generic card (`train_utils.generate_model_card`, a free function no
policy can override) with `train_config.json`. So after `lerobot-train --policy.push_to_hub=true` the repo holds the
scorer only, but its README is LeRobot's; `prefflow-push <run>` publishes the same files with our card and held-out
metrics in one commit. (0.6.1 called `policy.push_model_to_hub`, which we overrode to keep our card final; 0.7
deprecates it and no longer calls it.)

Loading (`PreTrainedPolicy.from_pretrained`, which lerobot-eval calls through `make_policy`) is overridden to
download only `*.json` and `*.safetensors` from the scorer repo, at the requested revision, before LeRobot reads it.
"""
