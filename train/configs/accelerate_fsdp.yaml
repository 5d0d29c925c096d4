# accelerate launch --config_file train/configs/accelerate_fsdp.yaml -m spatialvla.train.finetune --full ...
# Wraps each SigLIP encoder layer and Gemma2 decoder layer as one FSDP unit (full shard, bf16).
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: SiglipEncoderLayer,Gemma2DecoderLayer
  fsdp_reshard_after_forward: true
  fsdp_state_dict_type: SHARDED_STATE_DICT
  fsdp_cpu_ram_efficient_loading: true
  fsdp_offload_params: false
machine_rank: 0
mixed_precision: bf16
num_machines: 1
num_processes: 8
rdzv_backend: static
same_network: true
use_cpu: false
