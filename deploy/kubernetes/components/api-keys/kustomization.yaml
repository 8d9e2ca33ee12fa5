# API keys from the Secret `facestream-api-keys` (its `keys.txt`, in --api-keys-file's
# format):
#   kubectl create secret generic facestream-api-keys --from-file=keys.txt=./keys.txt
# The server reads it at start and again on SIGHUP; Kubernetes updates the mounted file
# when the Secret changes, but does not signal the process.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - target:
      kind: Deployment
      name: facestream
    patch: |-
      - op: add
        path: /spec/template/spec/volumes/-
        value:
          name: api-keys
          secret:
            secretName: facestream-api-keys
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value:
          name: api-keys
          mountPath: /etc/facestream/api-keys
          readOnly: true
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value:
          name: FACESTREAM_API_KEYS_FILE
          value: /etc/facestream/api-keys/keys.txt
