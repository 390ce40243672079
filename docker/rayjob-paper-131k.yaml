# KubeRay RayJob: a Ray cluster of pgsim CPU images that runs dags/paper-131k.yaml against an S3 store and a
# shared ledger, then shuts itself down. `kubectl apply -f docker/rayjob-paper-131k.yaml` after creating the
# Secret and the IAM role described in docker/README.md; replace BUCKET/PREFIX, ACCOUNT_ID and the image path.
# Credentials: none in this file. S3 through IRSA (the ServiceAccount's IAM role) or, where IRSA is not set up,
# the optional Secret pgsim-aws; the ledger URL from the Secret pgsim-ledger.
# Not applied from here (no Kubernetes); tests/test_docker.py checks it against pyproject and the pgsim CLI.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: pgsim-ray
  annotations:
    # IRSA: pods of this account get web-identity credentials for this role (S3 access to the store's bucket).
    eks.amazonaws.com/role-arn: arn:aws:iam::ACCOUNT_ID:role/pgsim-store
---
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: pgsim-paper-131k
spec:
  # HTTPMode: the operator posts the entrypoint to the dashboard's Jobs API as written, so "$PGSIM_LEDGER" is
  # expanded by the driver's shell on the head, from the head's Secret-backed env, and the URL appears in no job
  # record or submitter pod. (K8sJobMode would expand it in a submitter pod that has no such variable.)
  submissionMode: HTTPMode
  # The image's working directory holds dags/; resubmitting skips the cells the store already has.
  entrypoint: >-
    cd /opt/pgsim &&
    pgsim run dags/paper-131k.yaml --address auto --store s3://BUCKET/PREFIX --ledger "$PGSIM_LEDGER"
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  # A retry builds a fresh cluster and reruns the entrypoint; finished cells are skipped, so retries are cheap.
  backoffLimit: 2
  activeDeadlineSeconds: 172800
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        # No cells on the head: it runs the GCS, the dashboard and the driver.
        num-cpus: "0"
        # The operator reaches the Jobs API through the head's in-cluster Service; nothing outside the cluster does.
        dashboard-host: "0.0.0.0"
        dashboard-port: "8265"
      template:
        spec:
          serviceAccountName: pgsim-ray
          containers:
            - name: ray-head
              image: pgsim/cpu:0.1.0
              workingDir: /opt/pgsim
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
              env:
                - name: PGSIM_LEDGER
                  valueFrom:
                    secretKeyRef: {name: pgsim-ledger, key: url}
                - name: AWS_ACCESS_KEY_ID
                  valueFrom:
                    secretKeyRef: {name: pgsim-aws, key: access_key_id, optional: true}
                - name: AWS_SECRET_ACCESS_KEY
                  valueFrom:
                    secretKeyRef: {name: pgsim-aws, key: secret_access_key, optional: true}
                # The store bucket's region.
                - {name: AWS_REGION, value: us-east-1}
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "4", memory: 8Gi}
              volumeMounts:
                - {name: shm, mountPath: /dev/shm}
          volumes:
            # Ray's object store; the container default of 64 MB would push it to disk.
            - name: shm
              emptyDir: {medium: Memory, sizeLimit: 2Gi}
    workerGroupSpecs:
      - groupName: cpu
        replicas: 4
        minReplicas: 1
        maxReplicas: 16
        rayStartParams: {}
        template:
          spec:
            serviceAccountName: pgsim-ray
            containers:
              - name: ray-worker
                image: pgsim/cpu:0.1.0
                workingDir: /opt/pgsim
                # Workers write parts, checkpoints and manifests to S3; only the driver uses the ledger.
                env:
                  - name: AWS_ACCESS_KEY_ID
                    valueFrom:
                      secretKeyRef: {name: pgsim-aws, key: access_key_id, optional: true}
                  - name: AWS_SECRET_ACCESS_KEY
                    valueFrom:
                      secretKeyRef: {name: pgsim-aws, key: secret_access_key, optional: true}
                  - {name: AWS_REGION, value: us-east-1}
                resources:
                  requests: {cpu: "8", memory: 16Gi}
                  limits: {cpu: "8", memory: 16Gi}
                volumeMounts:
                  - {name: shm, mountPath: /dev/shm}
            volumes:
              - name: shm
                emptyDir: {medium: Memory, sizeLimit: 4Gi}
