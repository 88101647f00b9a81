# Stage 1 of a collection job: every image's embedding once, into an embedding cache on the
# shared output volume (ReadWriteMany). An Indexed Job, one shard per completion index:
# `samatcher embed --shard i/n`. Entries are written atomically and keyed by content, so pods
# never clash and a retried pod skips what is done. Stage 2 is covis-indexed-job.yaml (its
# `--cache /out/embeddings` reads this cache); start it when this Job has completed:
#
#   kubectl apply -f examples/k8s/embed-indexed-job.yaml
#   kubectl wait --for=condition=complete --timeout=24h job/samatcher-embed
#   kubectl apply -f examples/k8s/covis-indexed-job.yaml
#
# Edit as for covis-indexed-job.yaml; keep `completions`, `parallelism` and SHARDS equal, and the
# preprocessing flags (--stride, --bgr) the same in both stages (they key the entries).
apiVersion: batch/v1
kind: Job
metadata:
  name: samatcher-embed
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 16
  backoffLimitPerIndex: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: embed
          image: registry.example.org/samatcher:0.1.0
          env:
            - name: SHARDS
              value: "16"
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec samatcher embed
              --model /models/samatcher.safetensors
              --images /data/images
              --list /data/pairs.txt
              -o /out/embeddings
              --shard "${JOB_COMPLETION_INDEX}/${SHARDS}"
          resources:
            limits:
              nvidia.com/gpu: 1
              memory: 16Gi
            requests:
              cpu: "4"
              memory: 8Gi
          volumeMounts:
            - { name: models, mountPath: /models, readOnly: true }
            - { name: data, mountPath: /data, readOnly: true }
            - { name: out, mountPath: /out }
      volumes:
        - name: models
          persistentVolumeClaim: { claimName: samatcher-models }
        - name: data
          persistentVolumeClaim: { claimName: covis-dataset }
        - name: out
          persistentVolumeClaim: { claimName: covis-output }
