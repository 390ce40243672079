# Ray cluster launcher config for a pgsim cluster on AWS: `ray up docker/ray-cluster-aws.yaml`.
# Every node runs the pgsim image (docker/cpu.Dockerfile; GPU workers docker/cuda.Dockerfile), pushed by you to a
# registry the nodes can pull from: replace pgsim/cpu and pgsim/cuda below with that path, keeping the tag.
# Credentials: none in this file. S3 (the store) is reached through each node's instance role (the containers run
# with host networking, so the instance metadata service answers them); the ledger URL, which may hold a password,
# is read from AWS Secrets Manager by the head's role at start-up (initialization_commands below).
# How to run dags/paper-131k.yaml on it: docker/README.md. Not launched from here (no cloud access);
# tests/test_docker.py checks it against Ray's own cluster-config schema.
cluster_name: pgsim

max_workers: 16
upscaling_speed: 1.0
idle_timeout_minutes: 10

docker:
  image: pgsim/cpu:0.1.0
  container_name: pgsim
  pull_before_run: true
  # Ray's object store lives in /dev/shm; Docker's default of 64 MB would push it to disk.
  run_options:
    - --ulimit nofile=65536:65536
    - --shm-size=8g
  # Only the driver (on the head) writes the ledger, so only the head container gets its URL.
  head_run_options:
    - --env-file=/home/ubuntu/pgsim-ledger.env

provider:
  type: aws
  region: us-east-1
  availability_zone: us-east-1a,us-east-1b
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  ray.head.default:
    # No cells on the head: it runs the GCS, the dashboard (Jobs API) and the pgsim driver.
    resources: {"CPU": 0}
    node_config:
      InstanceType: m6i.2xlarge
      # Ray's default Deep Learning AMI has Docker and the NVIDIA container toolkit; any AMI with Docker works.
      ImageId: latest_dlami
      # A role allowed s3:ListBucket/GetObject/PutObject/DeleteObject on the store's bucket and
      # secretsmanager:GetSecretValue on pgsim/ledger-url (ACCOUNT_ID: your account).
      IamInstanceProfile:
        Arn: arn:aws:iam::ACCOUNT_ID:instance-profile/pgsim-head
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 200
  ray.worker.cpu:
    min_workers: 2
    max_workers: 16
    resources: {}
    node_config:
      InstanceType: c6i.4xlarge
      ImageId: latest_dlami
      # S3 access to the store's bucket only; workers never read the ledger.
      IamInstanceProfile:
        Arn: arn:aws:iam::ACCOUNT_ID:instance-profile/pgsim-worker
      InstanceMarketOptions:
        MarketType: spot
  ray.worker.gpu:
    # GPU simulation (sim_backend physx_cuda); Ray adds --runtime=nvidia on hosts with the NVIDIA toolkit.
    min_workers: 0
    max_workers: 4
    resources: {}
    node_config:
      InstanceType: g5.2xlarge
      ImageId: latest_dlami
      IamInstanceProfile:
        Arn: arn:aws:iam::ACCOUNT_ID:instance-profile/pgsim-worker
    docker:
      worker_image: pgsim/cuda:0.1.0

head_node_type: ray.head.default

file_mounts: {}
cluster_synced_files: []
file_mounts_sync_continuously: false
rsync_exclude: []
rsync_filter: []

# Run on each host before its container starts. The head's instance role reads the ledger URL from Secrets Manager
# into a file only root and the ssh user can read; workers' roles cannot, and get an empty PGSIM_LEDGER.
initialization_commands:
  - >-
    umask 077;
    url="$(aws secretsmanager get-secret-value --secret-id pgsim/ledger-url --query SecretString --output text
    2>/dev/null || true)";
    printf 'PGSIM_LEDGER=%s\n' "$url" > /home/ubuntu/pgsim-ledger.env

# The image has pgsim and its pins installed; nothing to set up.
setup_commands: []
head_setup_commands: []
worker_setup_commands: []

# The dashboard serves the Jobs API (`pgsim submit/jobs/logs`) on port 8265. It has no authentication, so it binds
# the head's loopback only: reach it through `ray dashboard docker/ray-cluster-aws.yaml` (an SSH tunnel).
head_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536;
    ray start --head --port=6379 --object-manager-port=8076 --autoscaling-config=~/ray_bootstrap_config.yaml
    --include-dashboard=true --dashboard-host=127.0.0.1 --dashboard-port=8265 --disable-usage-stats

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076 --disable-usage-stats
