# 2-process CPU (gloo) DDP on one machine, as the tests run it:
#   accelerate launch --config_file train/configs/accelerate_cpu_ddp.yaml -m spatialvla.train.pretrain \
#       ... --use_cpu --ddp_backend gloo
# `distributed_type: MULTI_CPU` would make accelerate launch ONE process unless mpirun (+ a hostfile) is
# available; `MULTI_GPU` uses torch's elastic launcher (torchrun) to start `num_processes` ranks, and the
# script's `--use_cpu --ddp_backend gloo` keeps them on the CPU. Equivalent:
#   torchrun --nproc_per_node 2 -m spatialvla.train.pretrain ... --use_cpu --ddp_backend gloo
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
machine_rank: 0
num_machines: 1
num_processes: 2
gpu_ids: all
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
