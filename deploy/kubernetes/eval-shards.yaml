# The main job's evaluation as a Kubernetes Indexed Job: 4 pods, each running one shard
# (its index from JOB_COMPLETION_INDEX), each writing /results/shard-N on a shared volume.
# Then run merge.yaml. The image is one built from this repository with `must` on PATH
# and the repository (tasks/, models/, deploy/) in /must: the Dockerfile at the root.
#   kubectl apply -f deploy/kubernetes/eval-shards.yaml
#   kubectl wait --for=condition=complete --timeout=1h job/must-eval-shards
#   kubectl apply -f deploy/kubernetes/merge.yaml
apiVersion: batch/v1
kind: Job
metadata:
  name: must-eval-shards
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      # The image runs as user 10001 (Dockerfile): its group may write the results volume.
      securityContext:
        fsGroup: 10001
      containers:
        - name: shard
          image: must:latest
          workingDir: /must
          command: ["/bin/sh", "-c"]
          args:
            - SHARD="$JOB_COMPLETION_INDEX" SHARDS=4 RESULTS=/results JOB=eval bash deploy/run-shard.sh
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: must-results
