# Co-visibility for a pair file too big for one machine: a Kubernetes Indexed Job, one shard
# per completion index. Each pod runs `samatcher covis --pairs … --shard i/n` into the same
# output volume (ReadWriteMany); shards are disjoint (pair index mod n), each holds its own
# lock, and the union of their folders is exactly the unsharded run (tests/shards.rs). A pod
# that fails is retried (backoffLimitPerIndex) and resumes: finished pair folders are kept.
#
#   kubectl apply -f examples/k8s/covis-indexed-job.yaml
#
# Stage 2 of a collection job: `--cache /out/embeddings` reads the embeddings that
# embed-indexed-job.yaml made (stage 1), so no trunk is computed again here (an image missing
# from the cache is embedded and added). Without stage 1 it embeds each image once per pod.
#
# Edit: the image (one with the `samatcher` binary; without a GPU, add "--cpu" to the args and
# drop the nvidia.com/gpu limit), the claims holding the model, images and output, and keep
# `completions`, `parallelism` and SHARDS equal.
apiVersion: batch/v1
kind: Job
metadata:
  name: samatcher-covis
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 16
  backoffLimitPerIndex: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: covis
          image: registry.example.org/samatcher:0.1.0
          env:
            - name: SHARDS
              value: "16"
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec samatcher covis
              --model /models/samatcher.safetensors
              --pairs /data/pairs.txt
              --images /data/images
              -o /out/covis
              --cache /out/embeddings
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
