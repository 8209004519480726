# After must-eval-shards has completed: join /results/shard-* into /results/merged.
apiVersion: batch/v1
kind: Job
metadata:
  name: must-eval-merge
spec:
  completions: 1
  backoffLimit: 1
  template:
    spec:
      restartPolicy: Never
      # The image runs as user 10001 (Dockerfile): its group may write the results volume.
      securityContext:
        fsGroup: 10001
      containers:
        - name: merge
          image: must:latest
          workingDir: /must
          command: ["/bin/sh", "-c"]
          args:
            - RESULTS=/results bash deploy/merge-shards.sh
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: must-results
