"""Sharing `prefflow` scorers on the Hugging Face Hub: model cards, scorer-only uploads, safe downloads.

A scorer repo holds the scorer only: `model.safetensors` (the scorer's tensors, a few MB), `config.json` (with the
base reference and the base weights' fingerprint), the processors (`policy_*processor*.json` + their step
safetensors), `train_config.json` and our model card `README.md`. The base policy is never uploaded; loading
resolves it from the recorded reference (`base_path` + `base_revision`, overridable at load time) and checks it
against `base_fingerprint`.

LeRobot 0.6.1's end of training (`lerobot_train.py`, after "End of training") calls
`policy.push_model_to_hub(cfg, state_dict=..., dataset_meta=...)` (one commit: weights, config, README from
`policy.generate_model_card`, train config), then `preprocessor.push_to_hub(repo_id)` and
`postprocessor.push_to_hub(repo_id)` (one commit each, no README). `PrefflowHubMixin`
(`policies/prefflow/hub_mixin.py`) overrides the first two so the
README in the repo is ours and the upload is checked to be scorer-only; the processor commits do not touch it.

Loading (`PreTrainedPolicy.from_pretrained`, which lerobot-eval calls through `make_policy`) is overridden to
download only `*.json` and `*.safetensors` from the scorer repo, at the requested revision, before LeRobot reads it.
"""
