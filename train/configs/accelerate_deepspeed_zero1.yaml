# accelerate launch --config_file train/configs/accelerate_deepspeed_zero1.yaml -m spatialvla.train.pretrain ...
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  deepspeed_config_file: train/configs/ds_zero1.json
  zero3_init_flag: false
machine_rank: 0
num_machines: 1
num_processes: 8
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
