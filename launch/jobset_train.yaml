# Train across pods with jax.distributed on Kubernetes: a JobSet (https://jobset.sigs.k8s.io,
# its controller installed in the cluster) of NUM_PROCESSES pods, one training process
# each, every pod driving all the accelerators it is given (or its CPU cores).
#
#   kubectl apply -f launch/jobset_train.yaml
#   kubectl logs -f jobs/cotdrive-train-workers-0          # process 0: metrics, progress
#
# Edit before applying: the image (this repository installed, `pip install -e .`), the
# config and WORKDIR in `args`, the process count (parallelism, completions and
# JAX_NUM_PROCESSES, all three equal), resources, and the volume. The volume must be
# shared by every pod (ReadWriteMany: NFS, Filestore, EFS, ...): they all read the
# prepared data from it and orbax writes one checkpoint from all of them into WORKDIR.
# train.batch_size is the global batch: a multiple of the device count.
#
# How the processes find each other (cotdrive_jax/sharding.py): JobSet gives pod i of
# replicated job "workers" the DNS name cotdrive-train-workers-0-<i>.cotdrive-train
# (enableDNSHostnames; the subdomain defaults to the JobSet's name), so process 0's
# coordinator is at cotdrive-train-workers-0-0.cotdrive-train:1234; every pod gets that
# address, the process count, and its own id from its Indexed Job completion index.
# A failed pod makes the JobSet recreate every pod (failurePolicy), and the rerun resumes
# from WORKDIR's newest checkpoint (same process count: the data iterator is per process).
apiVersion: jobset.x-k8s.io/v1alpha2
kind: JobSet
metadata:
  name: cotdrive-train
spec:
  failurePolicy:
    maxRestarts: 3
  network:
    enableDNSHostnames: true
    publishNotReadyAddresses: true  # process 0 is reachable before every pod is ready
  replicatedJobs:
    - name: workers
      replicas: 1
      template:
        spec:
          completionMode: Indexed
          parallelism: 2            # NUM_PROCESSES
          completions: 2            # NUM_PROCESSES
          backoffLimit: 0           # restarts are the JobSet's (all pods together)
          template:
            spec:
              restartPolicy: Never
              containers:
                - name: train
                  image: REGISTRY/cotdrive-jax:latest       # this repository, installed
                  workingDir: /app                          # the repository root in the image
                  command: ["python", "-m", "cotdrive_jax.train"]
                  args:
                    - --config=configs/sumo_highway.py
                    - --config.data.windows=/runs/sumo_highway/windows
                    - --config.data.text=/runs/sumo_highway/text/highway
                    - --workdir=/runs/sumo_highway/train
                  env:
                    - name: JAX_COORDINATOR_ADDRESS
                      value: cotdrive-train-workers-0-0.cotdrive-train:1234
                    - name: JAX_NUM_PROCESSES
                      value: "2"                            # NUM_PROCESSES
                    - name: JAX_PROCESS_ID                  # 0 .. NUM_PROCESSES-1
                      valueFrom:
                        fieldRef:
                          fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
                    - name: COTDRIVE_DISTRIBUTED_TIMEOUT    # seconds to wait for all pods
                      value: "600"
                    - name: HF_HUB_OFFLINE
                      value: "1"
                    - name: JAX_COMPILATION_CACHE_DIR       # optional: shared compile cache
                      value: /runs/jax_cache
                  ports:
                    - containerPort: 1234                   # process 0's coordinator
                  resources:
                    requests:
                      cpu: "8"
                      memory: 32Gi
                    limits:
                      memory: 32Gi
                      # nvidia.com/gpu: 1                   # GPUs per pod
                  volumeMounts:
                    - name: runs
                      mountPath: /runs
              volumes:
                - name: runs
                  persistentVolumeClaim:
                    claimName: cotdrive-runs                # ReadWriteMany
